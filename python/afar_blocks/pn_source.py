"""pn_source: the AERPAW AFAR pilot (BPSK PN sequence, zero-stuffed, root-raised cosine, scaled), as a stream.

A thin shell over :class:`afar_blocks.core.waveform.PilotSpec`: sample k of the output is ``spec.stream``'s
sample k, which equals GNU Radio's own chain ``glfsr_source_b -> chunks_to_symbols_bc([-1, 1]) ->
interp_fir_filter_ccf(sps, firdes.root_raised_cosine(sps, fs, fs/sps, rolloff, ntaps)) -> multiply_const(amp)``
sample for sample, start-up transient included, at a fraction of its cost (one period is computed once).
"""
import numpy as np
from gnuradio import gr

from .core.waveform import PilotSpec


class pn_source(gr.sync_block):
    """The pilot, complex64 at ``samp_rate``. All PilotSpec parameters are settable; the defaults are AERPAW's
    AFAR channel sounder (degree 12, 16 samples per chip, RRC 0.99 over 161 taps, x0.6, 2 Msps)."""

    def __init__(self, degree=12, mask=0, seed=1, samples_per_chip=16, samp_rate=2e6, rolloff=0.99, ntaps=161,
                 amplitude=0.6):
        gr.sync_block.__init__(self, name="afar_pn_source", in_sig=None, out_sig=[np.complex64])
        self.spec = PilotSpec(degree=int(degree), mask=int(mask), seed=int(seed),
                              samples_per_chip=int(samples_per_chip), samp_rate=float(samp_rate),
                              rolloff=float(rolloff), ntaps=int(ntaps), amplitude=float(amplitude))
        _ = self.spec.period  # computed now, not in the first work call

    def work(self, input_items, output_items):
        out = output_items[0]
        out[:] = self.spec.stream(len(out), start=self.nitems_written(0))
        return len(out)
