"""The workflows: what a therapist or researcher runs, built on the layers below.

Layering (DESIGN §2; enforced by ``tests/test_architecture.py``): the numerical core
(``model``, ``trajectory``, ``emg``, ``hte``, ``fla``, ``mpc``, ``compiled``) knows no I/O;
``hardware``, ``control``, ``identification`` and ``storage`` build on it; the pure parts of
``report`` (metrics, cycles, events, digest, progress) turn arrays into numbers. The
workflows here use all of those and are used only by the edges above them: ``cli`` and the
report's rendering (``report.build``, ``report.calibration``, ``report.study``).

- :mod:`.calibration` — the calibration steps (exo, rom, limb, hte);
- :mod:`.session` — one supervised session in its real-time process;
  :mod:`.inprocess` runs one in this process (the virtual study);
  :mod:`.session_summary` the numbers a session prints; :mod:`.sessions` a subject's logs;
- :mod:`.simulate` — open-loop simulator logs (PD control, no MPC);
- :mod:`.protocol` and :mod:`.runner` — scripted protocols and their guided run;
- :mod:`.study` and :mod:`.study_state` — the virtual study and its resume state;
- :mod:`.virtual_subject` — the simulator's virtual subject of a profile.
- :mod:`.dial` — the compliance dial measured in closed loop (`benchmarks/aan_dial.py`).
"""
