id: afar_blocks_pn_source
label: AFAR PN Pilot Source
category: '[AFAR]/Sources'
flags: [ python ]

parameters:
-   id: samp_rate
    label: Sample Rate
    dtype: real
    default: samp_rate
-   id: degree
    label: LFSR Degree
    dtype: int
    default: '12'
-   id: mask
    label: LFSR Mask (0 = default)
    dtype: int
    default: '0'
    hide: part
-   id: seed
    label: LFSR Seed
    dtype: int
    default: '1'
    hide: part
-   id: samples_per_chip
    label: Samples per Chip
    dtype: int
    default: '16'
-   id: rolloff
    label: RRC Rolloff
    dtype: real
    default: '0.99'
-   id: ntaps
    label: RRC Taps
    dtype: int
    default: '161'
    hide: part
-   id: amplitude
    label: Amplitude
    dtype: real
    default: '0.6'

outputs:
-   domain: stream
    dtype: complex

asserts:
- ${ samp_rate > 0 }
- ${ 2 <= samples_per_chip }
- ${ 1 <= degree <= 32 }
- ${ 0 < rolloff <= 1 }
- ${ seed != 0 }

templates:
    imports: import afar_blocks
    make: afar_blocks.pn_source(degree=${degree}, mask=${mask}, seed=${seed}, samples_per_chip=${samples_per_chip},
        samp_rate=${samp_rate}, rolloff=${rolloff}, ntaps=${ntaps}, amplitude=${amplitude})

documentation: |-
    The AERPAW AFAR channel-sounder pilot: a BPSK pseudo-noise sequence from GNU Radio's Galois LFSR
    (glfsr_source_b(degree, True, mask, seed); bit 0 -> -1, bit 1 -> +1), zero-stuffed to the samples per chip,
    shaped by firdes.root_raised_cosine(sps, samp_rate, samp_rate/sps, rolloff, ntaps) and scaled by the amplitude.

    Defaults: degree 12 (4095 chips), 16 samples/chip, 2 Msps (125 kchip/s), RRC 0.99 over 161 taps, x0.6:
    one period is 32.76 ms. The output equals GNU Radio's own glfsr -> chunks_to_symbols -> interp_fir -> x0.6
    chain sample for sample, start-up transient included.

file_format: 1
