"""cfile_source: a raw complex64 file (GNU Radio's file sink format, interleaved float32 I/Q) as a stream.

A raw file carries no metadata: the sample rate is given (and announced downstream as an ``rx_rate`` tag). A
missing, empty or truncated file (a size that is not a whole number of 8-byte samples) raises
core.recording.RecordingError naming the file; an empty filename (GRC's default) one naming the parameter to
fill in. Without time stamps, a sounder downstream times its readings from its own start_time and the sample
count.
"""
from ._recording_source import RecordingSource, given_path, require_recording  # noqa: F401 (for snippets)
from .core.recording import open_cfile


LABEL = "File (.cfile, complex64)"  # the filename parameter's label in grc/afar_blocks_cfile_source.block.yml


class cfile_source(RecordingSource):
    """Replays ``filename`` at ``samp_rate``; ``repeat`` loops it."""

    def __init__(self, filename, samp_rate, repeat=False):
        rec = open_cfile(given_path(filename, LABEL, "filename"), samp_rate)
        RecordingSource.__init__(self, "afar_cfile_source", rec, repeat)
