"""zmq_publisher: publishes the messages it receives as JSON on a ZMQ PUB socket (loopback by default)."""
from gnuradio import gr

from .core.publisher import JsonPublisher
from .pmtutil import from_pmt, register_port_handlers

DEFAULT_TOPICS = ("status", "sample", "estimate", "map", "telemetry", "target")


class zmq_publisher(gr.basic_block):
    """One message input port per topic; each PMT dict received is sent as (topic, JSON). Sending never blocks
    the flowgraph (a full queue drops and counts)."""

    def __init__(self, endpoint="tcp://127.0.0.1:5556", topics=DEFAULT_TOPICS, allow_remote=False):
        gr.basic_block.__init__(self, name="afar_zmq_publisher", in_sig=None, out_sig=None)
        self._pub = JsonPublisher(endpoint, allow_remote=allow_remote)
        self.endpoint = self._pub.endpoint
        self.errors = 0
        register_port_handlers(self, topics, self._handle)

    def _handle(self, topic, msg):
        try:
            self._pub.publish(topic, from_pmt(msg))
        except ValueError:
            self.errors += 1

    def publish(self, topic: str, msg: dict) -> bool:
        """Publish a dict from Python (the flowgraph's owner: e.g. the twin's truth), beside the ports'."""
        return self._pub.publish(topic, msg)

    @property
    def sent(self):
        return self._pub.sent

    def stop(self):
        self._pub.close()
        return True
