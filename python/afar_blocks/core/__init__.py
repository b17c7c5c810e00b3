"""gr-afar's core: pure numpy/scipy/scikit-learn code, no GNU Radio import, usable and tested without a
flowgraph. One concept per module; the GNU Radio blocks in the parent package are thin shells over these."""
