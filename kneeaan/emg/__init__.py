"""EMG processing for the control loop and offline analysis.

- :mod:`kneeaan.emg.envelope`: band-pass → rectify → low-pass envelope, offline
  (:func:`envelope`) and streaming (:class:`EnvelopeFilter`), resampling to the control
  rate, and the group delay of the causal chain;
- :mod:`kneeaan.emg.checks`: per-channel signal checks with typed verdicts.

Arrays are ``(n_samples, n_channels)`` in mV, channel 0 the extensor (vastus medialis),
channel 1 the flexor (biceps femoris).
"""

from kneeaan.emg.checks import (
    HTE_BLOCKING,
    ChannelVerdict,
    SignalCheckSettings,
    SignalFault,
    SignalMonitor,
    SignalVerdict,
    check_window,
)
from kneeaan.emg.envelope import (
    EnvelopeDelay,
    EnvelopeDesign,
    EnvelopeFilter,
    EnvelopeSettings,
    EnvelopeWarning,
    causal_delay,
    control_rate_envelope,
    design_envelope,
    envelope,
    hold_at,
)

__all__ = [
    "HTE_BLOCKING", "ChannelVerdict", "EnvelopeDelay", "EnvelopeDesign", "EnvelopeFilter",
    "EnvelopeSettings", "EnvelopeWarning", "SignalCheckSettings", "SignalFault",
    "SignalMonitor", "SignalVerdict", "causal_delay", "check_window", "control_rate_envelope",
    "design_envelope", "envelope", "hold_at",
]
