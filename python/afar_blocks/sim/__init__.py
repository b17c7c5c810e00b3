"""The digital twin: channel emulator, MAVLink vehicle emulator, Monte Carlo runner (pure Python; the IQ-level
twin's GNU Radio source lives in the parent package as ``twin_source``)."""
