"""The law's handling of genuine MPC failures (DESIGN §6): the shifted previous plan, no
cold reset of the solver; the solver itself leaves a warm start that keeps failing.

The tick QP is limited to two active-set changes (``qp_max_iter_tick=2``) so that a
resisting human makes real qrqp failures (iteration limit) in closed loop on the simulator;
with the default limit of 50 these runs have none (docs/mpc.md).
"""

import numpy as np
from control_truth import run_law, truth_config

from kneeaan.control.flags import Flag
from kneeaan.control.law import ControlLaw
from kneeaan.mpc import MpcStatus


def test_qp_failures_fall_back_on_the_plan_without_a_cold_reset():
    law = ControlLaw.from_config(truth_config("paper", mpc={"qp_max_iter_tick": 2}))
    solver = law._solver
    results, resets = [], []
    solve, reset = solver.solve, solver.reset

    def recording_solve(*args, **kwargs):
        tau_e = solve(*args, **kwargs)  # the law's tick calls solve, the warm-up step
        results.append(solver.result())
        return tau_e

    def recording_reset():
        resets.append(len(results))
        reset()

    solver.solve, solver.reset = recording_solve, recording_reset
    run = run_law(law, "ER", 2.2)
    # results[0] is the warm-up solve of law.start; results[i] belongs to tick i - 1
    ticks = results[1:]
    status = np.array([r.status.value for r in ticks])
    failed = status == MpcStatus.QP_FAILURE.value
    assert failed.sum() >= 3 and set(status[~failed]) == {"ok"}
    assert resets == [0]  # only law.start resets the solver
    rec = run.records
    assert "safe-stop" not in run.kinds
    # every failure streak but one still open when the run ends is followed by a recovery
    open_at_end = int(failed[-1])
    assert run.kinds.count("mpc-failure") == run.kinds.count("mpc-recovered") + open_at_end
    assert run.kinds.count("mpc-recovered") >= 1
    # each failed tick uses the last good plan at its age; the supervisor only clamps
    fallback = (rec["flags"] & Flag.MPC_FALLBACK) != 0
    np.testing.assert_array_equal(fallback, failed)
    for i in np.flatnonzero(failed):
        planned = ticks[i].planned_torque(ticks[i].plan_age_s)
        assert rec["tau_e"][i] == np.clip(planned, -25.0, 25.0)
        assert ticks[i].iterations == 1  # a warm tick, not a cold solve
    # a failure streak lasts at most cold_restart_after ticks: then the solver solves cold
    limit = law.cfg.mpc.cold_restart_after
    edges = np.diff(np.concatenate([[0], failed.astype(int), [0]]))
    streaks = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert streaks.max() <= limit < law.cfg.safety.max_fallback_ticks
    after = np.flatnonzero(edges == -1)
    after = after[after < len(ticks)]
    assert all(ticks[i].ok for i in after)
