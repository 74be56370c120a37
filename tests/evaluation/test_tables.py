"""Aggregation into Tables II-IV."""

import json

import pytest

from fbmpc_gym.evaluation.tables import aggregate


def record(controller, pid, tilt, seed, e_p, e_l, l_max, brk, e_t, status="ok"):
    metrics = dict(position_mae_mm=e_p, force_mae_n=e_l, force_max_n=l_max, break_pct=brk,
                   torque_mae_nm=e_t, n_samples=3501)
    return dict(controller=controller, pid=pid, tilt_deg=tilt, seed=seed, status=status,
                reason=None if status == "ok" else "policy raised", metrics=metrics if status == "ok" else None)


RECORDS = [
    record("force", False, 4.0, 0, 4.0, 10.0, 100.0, 0.0, 3.0),
    record("force", False, 0.0, 0, 6.0, 14.0, 120.0, 1.0, 5.0),
    record("force", False, -4.0, 0, 0, 0, 0, 0, 0, status="failed"),
    record("force", True, 4.0, 0, 3.0, 2.0, 110.0, 0.0, 1.0),
    record("force", True, 0.0, 0, 3.0, 4.0, 111.0, 0.0, 1.0),
    record("classical", True, 4.0, 0, 8.0, 15.0, 180.0, 0.0, 0.5),
]


def test_mean_std_max_and_failed_runs_left_out():
    table = aggregate(RECORDS)
    g = table.group("force", False)
    assert (g.n_ok, g.n_failed) == (2, 1)
    assert g.metrics["position_mae_mm"].mean == pytest.approx(5.0)
    assert g.metrics["position_mae_mm"].std == pytest.approx(1.0)
    assert g.metrics["force_max_n"].max == pytest.approx(120.0)
    assert g.metrics["break_pct"].max == pytest.approx(1.0)
    assert "policy raised" in g.failures[0]
    assert table.controllers == ["force", "classical"]


def test_deltas_without_minus_with_pid_and_paired_std():
    table = aggregate(RECORDS)
    d = {x.metric: x for x in table.deltas if x.controller == "force"}
    assert d["force_mae_n"].mean == pytest.approx(12.0 - 3.0)
    # Paired differences 8 and 10: std 1.
    assert d["force_mae_n"].std == pytest.approx(1.0) and d["force_mae_n"].n_pairs == 2
    assert d["torque_mae_nm"].mean == pytest.approx(3.0)
    assert not any(x.controller == "classical" for x in table.deltas)  # only one PID setting


def test_outputs_have_paper_layout_and_no_nan():
    table = aggregate(RECORDS, title="test")
    md = table.to_markdown()
    for heading in ("Table II", "Table III", "Table IV"):
        assert heading in md
    assert "5.00 ± 1.00" in md and "4.59 ± 0.01" in md  # ours and the paper's E_P, force, no PID
    assert "8.51 ± 1.87" in md  # paper's ΔE_λ of force-feedback
    assert "2 / 1" in md  # runs ok / failed
    json.loads(table.to_json(), parse_constant=lambda c: pytest.fail(f"JSON has {c}"))
    csv_text = table.to_csv()
    assert csv_text.splitlines()[0].startswith("table,controller,pid,metric")
    assert "nan" not in csv_text.lower()


def test_behaviour_metrics_rows_for_runs_that_report_them():
    records = [dict(r, metrics=dict(r["metrics"])) for r in RECORDS if r["status"] == "ok"]
    for r, (chatter, ratio, conv) in zip(records, [(1.0, 0.5, 100.0), (3.0, 0.9, 90.0),
                                                    (0.5, 1.2, 96.0), (1.5, 0.8, 98.0)]):
        r["metrics"].update(chatter_nm=chatter, velocity_ratio_max=ratio, converged_pct=conv,
                            mean_iterations=4.0)
    # the classical run reports no solver (None), like an RL policy
    records[-1]["metrics"].update(chatter_nm=2.0, velocity_ratio_max=0.7, converged_pct=None,
                                  mean_iterations=None)
    table = aggregate(records)
    off, on = table.group("force", False), table.group("force", True)
    assert off.metrics["chatter_nm"].mean == pytest.approx(2.0)
    assert off.metrics["chatter_nm"].std == pytest.approx(1.0)
    assert on.metrics["velocity_ratio_max"].max == pytest.approx(1.2)
    assert on.metrics["converged_pct"].mean == pytest.approx(97.0)
    assert "converged_pct" not in table.group("classical", True).metrics
    md = table.to_markdown()
    assert "| chatter (N·m/step), mean ± std | 2.00 ± 1.00 |" in md
    assert "| peak dq/dq_max (–), max | 1.20 |" in md
    # the paper has no such rows: its cells are empty
    assert "| converged (%), mean ± std | 97.00 ± 1.00 | — | — | — |" in md
    assert {"chatter_nm", "converged_pct"} <= {row["metric"] for row in table.rows()}
    # records without them (older studies) give the paper's rows only
    assert "chatter" not in aggregate(RECORDS).to_markdown()


def test_event_metrics_rows_give_median_and_max_and_the_runs_that_lifted_off():
    records = [dict(r, metrics=dict(r["metrics"])) for r in RECORDS if r["status"] == "ok"]
    # the force MPC with the PID: two runs; the push errors are pooled over every push
    records[2]["metrics"].update(landing_overshoot_n=10.0, liftoff_samples=0, liftoff_max_ms=0.0,
                                 push_force_mae_n=[2.0, 4.0], after_push_force_mae_n=[1.0, None])
    records[3]["metrics"].update(landing_overshoot_n=14.0, liftoff_samples=30, liftoff_max_ms=24.0,
                                 push_force_mae_n=[9.0], after_push_force_mae_n=[3.0])
    table = aggregate(records)
    on = table.group("force", True)
    assert on.metrics["landing_overshoot_n"].median == pytest.approx(12.0)
    assert on.metrics["landing_overshoot_n"].max == pytest.approx(14.0)
    assert on.metrics["liftoff_samples"].n_positive == 1 and on.metrics["liftoff_samples"].n == 2
    assert on.metrics["push_force_mae_n"].median == pytest.approx(4.0)  # of 2, 4, 9
    assert on.metrics["after_push_force_mae_n"].n == 2  # the push without a second after it: none
    md = table.to_markdown()
    assert "| landing overshoot (N), median / max | 12.00 / 14.00 |" in md
    assert "| lift-off samples (samples), median / max | 15.00 / 30.00 (1 of 2 runs) |" in md
    assert "| E_λ in push (N), median / max | 4.00 / 9.00 |" in md
    rows = [r for r in table.rows() if r["metric"] == "landing_overshoot_n"]
    assert [(r["aggregate"], r["value"]) for r in rows] == [("median", 12.0), ("max", 14.0)]
    assert "landing overshoot" not in aggregate(RECORDS).to_markdown()  # older records: no rows
