id: afar_blocks_realtime_source
label: AFAR Real-Time Source (drops like UHD)
category: '[AFAR]/Sources'
flags: [ python ]

parameters:
-   id: samp_rate
    label: Sample Rate
    dtype: real
    default: samp_rate
-   id: kind
    label: Samples
    dtype: enum
    default: '"pn"'
    options: ['"pn"', '"noise"', '"file"']
    option_labels: [AFAR pilot in noise, Noise only (pilot absent), Complex file (loop)]
-   id: path
    label: File (complex64)
    dtype: file_open
    default: ''
    hide: ${ 'none' if kind == '"file"' else 'all' }
-   id: ecn0_db
    label: Ec/N0 (dB)
    dtype: real
    default: '10.0'
    hide: ${ 'none' if kind == '"pn"' else 'all' }
-   id: cfo_hz
    label: Carrier Offset (Hz)
    dtype: real
    default: '0.0'
    hide: ${ 'none' if kind == '"pn"' else 'all' }
-   id: seed
    label: Noise Seed
    dtype: int
    default: '0'
    hide: part
-   id: epoch
    label: Time of the First Sample (s, or "now")
    dtype: raw
    default: '"now"'
-   id: buffer_s
    label: Buffer (s) before an overflow
    dtype: real
    default: '0.25'
-   id: chunk
    label: Samples per Chunk
    dtype: int
    default: '16384'
    hide: part
-   id: print_overflows
    label: Print "O" on Overflow
    dtype: bool
    default: 'True'
    options: ['True', 'False']
    hide: part

outputs:
-   domain: stream
    dtype: complex

asserts:
- ${ samp_rate > 0 }
- ${ buffer_s > 0 }
- ${ chunk > 0 }

templates:
    imports: import afar_blocks
    make: afar_blocks.realtime_source(samp_rate=${samp_rate}, kind=${kind}, path=${path}, ecn0_db=${ecn0_db},
        cfo_hz=${cfo_hz}, seed=${seed}, epoch=${epoch}, buffer_s=${buffer_s}, chunk=${chunk},
        print_overflows=${print_overflows})

documentation: |-
    Samples made on the wall clock at the sample rate by a producer thread of their own (as UHD's transport
    thread), into a bounded buffer; what the flowgraph does not take in time is lost, as after a B210 overflow:
    "O" on stderr (rate-limited), and the next sample delivered carries a fresh rx_time tag (uint64 secs,
    double frac), as gr-uhd tags it; the first sample carries rx_time and rx_rate.

    Use it in place of a USRP source to prove a receive chain at wall-clock speed: counters overflows(),
    lost_samples(), late_samples() (the generator itself fell behind) and stats().

    Samples: the AFAR pilot at an Ec/N0 in white noise, noise only (the pilot absent), or a complex64 file in a loop.
    In Python, generator= takes any callable n -> samples (e.g. IqTwin.generate).

file_format: 1
