"""Conversions between gr-afar's message dicts and PMT dicts (the wire format between blocks)."""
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
