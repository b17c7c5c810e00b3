"""sigmf_source: a SigMF recording (cf32_le or ci16_le) as a complex stream, with its time stamps as tags.

The file is opened and validated when the block is made (core.recording.open_sigmf): a missing, truncated or
inconsistent recording, or an unsupported datatype, raises core.recording.RecordingError naming the file and the
problem; an empty filename (GRC's default) one naming the parameter to fill in. Sample rate and centre frequency
come from the metadata (``samp_rate()``, ``frequency()``); every capture segment's core:datetime becomes an
``rx_time`` tag on its first sample, so readings from a replayed recording carry the recording's own times.
"""
from ._recording_source import RecordingSource, given_path, require_recording  # noqa: F401 (for snippets)
from .core.recording import open_sigmf


LABEL = "Recording (.sigmf-meta)"  # the filename parameter's label in grc/afar_blocks_sigmf_source.block.yml


class sigmf_source(RecordingSource):
    """Replays ``filename`` (the .sigmf-meta, the .sigmf-data or their base name); ``repeat`` loops it."""

    def __init__(self, filename, repeat=False):
        rec = open_sigmf(given_path(filename, LABEL, "filename"))
        RecordingSource.__init__(self, "afar_sigmf_source", rec, repeat)
