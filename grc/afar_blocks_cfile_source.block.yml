id: afar_blocks_cfile_source
label: AFAR Complex File Source
category: '[AFAR]/Sources'
flags: [ python ]

parameters:
-   id: filename
    label: File (.cfile, complex64)
    dtype: file_open
    default: ''
-   id: samp_rate
    label: Sample Rate
    dtype: real
    default: samp_rate
-   id: repeat
    label: Repeat
    dtype: bool
    default: 'False'
    options: ['True', 'False']
    option_labels: ['Yes', 'No']

outputs:
-   domain: stream
    dtype: complex

asserts:
- ${ samp_rate > 0 }

templates:
    imports: import afar_blocks
    make: afar_blocks.cfile_source(${filename}, ${samp_rate}, repeat=${repeat})

documentation: |-
    Replays a raw complex64 file (interleaved little-endian float32 I/Q, as GNU Radio's file sink writes it) at the
    given sample rate, announced downstream as an rx_rate tag. A missing, empty or truncated file (not a whole
    number of 8-byte samples) stops the flowgraph with an error naming the file.

file_format: 1
