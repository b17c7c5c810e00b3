"""zmq_publisher: publishes the messages it receives as JSON on a ZMQ PUB socket (loopback by default)."""
import pmt
from gnuradio import gr

from .core.publisher import JsonPublisher
from .pmtutil import from_pmt

DEFAULT_TOPICS = ("status", "sample", "estimate", "map", "telemetry", "target")


class zmq_publisher(gr.basic_block):
    """One message input port per topic; each PMT dict received is sent as (topic, JSON). Sending never blocks
    the flowgraph (a full queue drops and counts)."""

    def __init__(self, endpoint="tcp://127.0.0.1:5556", topics=DEFAULT_TOPICS, allow_remote=False):
        gr.basic_block.__init__(self, name="afar_zmq_publisher", in_sig=None, out_sig=None)
        self._pub = JsonPublisher(endpoint, allow_remote=allow_remote)
        self.endpoint = self._pub.endpoint
        self.errors = 0
        for topic in topics:
            self.message_port_register_in(pmt.intern(topic))
            # GNU Radio 3.10 calls a Python message handler by its name on the block: give each one a name.
            def handler(msg, t=topic):
                self._handle(t, msg)
            handler.__name__ = f"_handle_{topic}"
            setattr(self, handler.__name__, handler)
            self.set_msg_handler(pmt.intern(topic), handler)

    def _handle(self, topic, msg):
        try:
            self._pub.publish(topic, from_pmt(msg))
        except ValueError:
            self.errors += 1

    @property
    def sent(self):
        return self._pub.sent

    def stop(self):
        self._pub.close()
        return True
