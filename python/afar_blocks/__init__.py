"""gr-afar: a GNU Radio 3.10 package that flies a drone to find a hidden radio transmitter.

The GNU Radio blocks are imported lazily (``afar_blocks.pn_sounder`` and so on), so that ``afar_blocks.core``
and ``afar_blocks.sim`` stay usable without loading GNU Radio.
"""
import importlib
import sys
import types

__version__ = "0.1.0"

# block name -> module that defines it (one block per file)
_BLOCKS = {
    "pn_source": "pn_source",
    "pn_sounder": "pn_sounder",
    "sigmf_source": "sigmf_source",
    "cfile_source": "cfile_source",
    "sample_filter": "sample_filter",
    "radio_mapper": "radio_mapper",
    "mavlink_bridge": "mavlink_bridge",
    "twin_source": "twin_source",
    "zmq_publisher": "zmq_publisher",
    "mission_control": "mission_control",
    "realtime_source": "realtime_source",
}


def __getattr__(name):
    if name in _BLOCKS:
        mod = importlib.import_module(f".{_BLOCKS[name]}", __name__)
        return getattr(mod, name)
    raise AttributeError(f"module 'afar_blocks' has no attribute {name!r}")


class _Package(types.ModuleType):
    """Python's import system binds a freshly imported submodule as an attribute of its package, which would
    turn ``afar_blocks.pn_source`` into the module ``pn_source.py`` as soon as it is imported (a second
    ``afar_blocks.pn_source(...)``, as GRC generates for two such blocks, would then fail): for block names,
    the block class is bound instead of its module."""

    def __setattr__(self, name, value):
        if name in _BLOCKS and isinstance(value, types.ModuleType) and hasattr(value, name):
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __dir__():
    return sorted(list(globals()) + list(_BLOCKS))
