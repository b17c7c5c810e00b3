"""Conversions between gr-afar's message dicts and PMT dicts (the wire format between blocks)."""
import json
import queue
import threading

import pmt

from .core.messages import clean


def to_pmt(msg: dict):
    """A PMT dict with symbol keys from a dict of str/float/int/bool values."""
    d = pmt.make_dict()
    for k, v in clean(msg).items():
        d = pmt.dict_add(d, pmt.intern(str(k)), pmt.to_pmt(v))
    return d


def from_pmt(p) -> dict:
    """A Python dict from a PMT dict (or a pair whose car is a PMT dict, as some blocks send); ValueError
    otherwise."""
    if pmt.is_pair(p) and not pmt.is_dict(p):
        p = pmt.car(p)
    if not pmt.is_dict(p):
        raise ValueError(f"expected a PMT dict, got {pmt.write_string(p)[:80]}")
    out = pmt.to_python(p)
    if not isinstance(out, dict):
        raise ValueError("PMT dict did not convert to a dict")
    return {str(k): v for k, v in out.items()}


def json_config(config, what: str) -> dict:
    """A block's config parameter as a dict: a dict, a JSON object in a string, or empty (None, "", {}).
    Anything else is a ValueError that names ``what`` (e.g. "sample_filter config")."""
    if config in (None, "", {}):
        return {}
    if isinstance(config, dict):
        return config
    try:
        d = json.loads(config)
    except (TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} must be a dict or a JSON object, got {config!r} ({exc})") from exc
    if not isinstance(d, dict):
        raise ValueError(f"{what} must be a JSON object, got {config!r}")
    return d


def register_port_handlers(block, ports, handle):
    """Register each of ``ports`` as a message input of ``block`` whose messages go to ``handle(port, msg)``.
    GNU Radio 3.10 calls a Python message handler by its name on the block, so each port gets a handler of its
    own, named ``_handle_<port>`` and set on the block (a lambda or a partial fails at run time)."""
    for port in ports:
        block.message_port_register_in(pmt.intern(port))

        def handler(msg, p=port):
            handle(p, msg)
        handler.__name__ = f"_handle_{port}"
        setattr(block, handler.__name__, handler)
        block.set_msg_handler(pmt.intern(port), handler)


STOP = object()   # the sentinel that ends a block's thread


class QueuedHandlers:
    """What a message block's handlers and life cycle share: a handler only converts the PMT dict and enqueues
    it (``_put``) for the block's own thread; a full queue is counted in ``dropped``, a malformed message in
    ``errors`` (``last_error`` says what), never raised into GNU Radio's message thread. ``start``/``stop`` run
    and end that thread (``_run``, which returns on ``STOP``)."""

    _thread_name = "afar-block"
    _stop_timeout_s = 5.0

    def _init_queue(self, max_queue: int):
        self._q = queue.Queue(maxsize=int(max_queue))
        self._thread = None
        self._n_in = 0        # messages enqueued (written by GNU Radio's thread only)
        self._n_done = 0      # messages handled (written by the block's thread only)
        self.dropped = 0
        self.errors = 0
        self.last_error = ""

    def _put(self, kind, msg):
        try:
            self._q.put_nowait((kind, from_pmt(msg)))
            self._n_in += 1
        except queue.Full:
            self.dropped += 1
        except ValueError as exc:
            self._error(f"{kind}: {exc}")

    def _error(self, text):
        self.errors += 1
        self.last_error = text

    def start(self):
        self._thread = threading.Thread(target=self._run, name=self._thread_name, daemon=True)
        self._thread.start()
        return True

    def stop(self):
        if self._thread is not None:
            self._q.put(STOP)
            self._thread.join(timeout=self._stop_timeout_s)
            self._thread = None
        return True
