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


def test_table_iv_mean_is_over_every_ok_run_not_only_the_pairs():
    """Without PID: E_λ 10 and 14 (tilts 4, 0) and 30 at tilt −2, which has no run with PID;
    with PID: 2 and 4 (tilts 4, 0) and 12 at tilt 2, unpaired too. ΔE_λ = mean(10, 14, 30) −
    mean(2, 4, 12) = 18 − 6 = 12; the std is that of the 2 paired differences (8, 10): 1."""
    records = [r for r in RECORDS if r["controller"] == "force"] + [
        record("force", False, -2.0, 0, 1.0, 30.0, 90.0, 0.0, 7.0),
        record("force", True, 2.0, 0, 1.0, 12.0, 90.0, 0.0, 4.0),
        record("force", True, -4.0, 0, 0, 0, 0, 0, 0, status="failed"),
    ]
    d = {x.metric: x for x in aggregate(records).deltas}
    assert d["force_mae_n"].mean == pytest.approx(12.0)
    assert (d["force_mae_n"].std, d["force_mae_n"].n_pairs) == (pytest.approx(1.0), 2)
    assert d["torque_mae_nm"].mean == pytest.approx((3.0 + 5.0 + 7.0) / 3 - (1.0 + 1.0 + 4.0) / 3)
    # no pair at all: the mean difference, and no std
    unpaired = [record("force", False, 4.0, 0, 1, 10.0, 1, 0, 1), record("force", True, 0.0, 1, 1, 4.0, 1, 0, 1)]
    only = {x.metric: x for x in aggregate(unpaired).deltas}["force_mae_n"]
    assert (only.mean, only.std, only.n_pairs) == (6.0, None, 0)


# --------------------------------------------------------------------------- the whole outputs
# Hand-built runs: force with and without PID (one pair, one unpaired run each side, a failed
# run, an ok run without metrics), impedance with PID only, behaviour metrics in two runs.
RECS = [
    record("force", False, 4.0, 0, 4.0, 10.0, 100.0, 0.0, 3.0),
    record("force", False, -2.0, 1, 6.0, 14.0, 120.0, 1.5, 5.0),
    record("force", True, 4.0, 0, 3.0, 2.0, 110.0, 0.0, 1.0),
    record("force", True, 0.0, 0, 0, 0, 0, 0, 0, status="failed"),
    dict(record("force", True, 2.0, 3, 0, 0, 0, 0, 0), metrics=None),
    record("impedance", True, 4.0, 0, 8.25, 15.5, 180.0, 0.25, 0.5),
]
RECS[0]["metrics"].update(chatter_nm=1.0, velocity_ratio_max=0.5, converged_pct=100.0, mean_iterations=3.0)
RECS[1]["metrics"].update(chatter_nm=3.0, velocity_ratio_max=0.75, converged_pct=90.0, mean_iterations=5.0)
ARMS = [dict(record("force", True, 0.0, 0, 2.5, 3.5, 60.0, 0.0, 1.25), robot="panda"),
        dict(record("force", True, 0.0, 0, 1.0, 2.0, 55.0, 0.0, 0.75), robot="iiwa14"),
        dict(record("force", True, 4.0, 0, 0, 0, 0, 0, 0, status="failed"), robot="panda")]


GOLDEN_MARKDOWN = """\
## probe

### Table II — without low-level torque PID

| metric | force (ours) | force (paper) | impedance (ours) | impedance (paper) |
|---|---|---|---|---|
| E_P (mm), mean ± std | 5.00 ± 1.00 | 4.59 ± 0.01 | — | — |
| E_λ (N), mean ± std | 12.00 ± 2.00 | 10.55 ± 4.40 | — | — |
| λ_max (N), max | 120.00 | 110.95 | — | — |
| t_break (%), max | 1.50 | 0.00 | — | — |
| E_τ (N·m), mean ± std | 4.00 ± 1.00 | — | — | — |
| chatter (N·m/step), mean ± std | 2.00 ± 1.00 | — | — | — |
| peak dq/dq_max (–), max | 0.75 | — | — | — |
| converged (%), mean ± std | 95.00 ± 5.00 | — | — | — |
| iterations (–), mean ± std | 4.00 ± 1.00 | — | — | — |
| runs ok / failed | 2 / 0 |  | — |  |

### Table III — with low-level torque PID

| metric | force (ours) | force (paper) | impedance (ours) | impedance (paper) |
|---|---|---|---|---|
| E_P (mm), mean ± std | 3.00 ± 0.00 | 3.07 ± 0.01 | 8.25 ± 0.00 | — |
| E_λ (N), mean ± std | 2.00 ± 0.00 | 2.04 ± 0.01 | 15.50 ± 0.00 | — |
| λ_max (N), max | 110.00 | 111.97 | 180.00 | — |
| t_break (%), max | 0.00 | 0.00 | 0.25 | — |
| E_τ (N·m), mean ± std | 1.00 ± 0.00 | — | 0.50 ± 0.00 | — |
| runs ok / failed | 1 / 2 |  | 1 / 0 |  |

### Table IV — change without minus with PID

| metric | force (ours) | force (paper) |
|---|---|---|
| ΔE_λ (N), mean ± std | 10.00 ± 0.00 | 8.51 ± 1.87 |
| ΔE_τ (N·m), mean ± std | 3.00 ± 0.00 | 1.95 ± 0.26 |

Runs aggregated: 4; failed (left out): 2; unreadable run files skipped: 1. E_P: mean over circle-phase samples of the norm of the 2D tangential error.

Failed runs:

- force pid-on tilt 0.0° seed 0: policy raised
- force pid-on tilt 2.0° seed 3: no metrics (episode ended before the circle phase)

Skipped (not readable run records):

- runs/bad.json
"""


GOLDEN_CSV = """\
table,controller,pid,metric,symbol,unit,aggregate,value,std,paper_value,paper_std,n_ok,n_failed
II,force,off,position_mae_mm,E_P,mm,mean,5.0,1.0,4.59,0.01,2,0
II,force,off,force_mae_n,E_λ,N,mean,12.0,2.0,10.55,4.4,2,0
II,force,off,force_max_n,λ_max,N,max,120.0,,110.95,,2,0
II,force,off,break_pct,t_break,%,max,1.5,,0.0,,2,0
II,force,off,torque_mae_nm,E_τ,N·m,mean,4.0,1.0,,,2,0
II,force,off,chatter_nm,chatter,N·m/step,mean,2.0,1.0,,,2,0
II,force,off,velocity_ratio_max,peak dq/dq_max,–,max,0.75,,,,2,0
II,force,off,converged_pct,converged,%,mean,95.0,5.0,,,2,0
II,force,off,mean_iterations,iterations,–,mean,4.0,1.0,,,2,0
III,force,on,position_mae_mm,E_P,mm,mean,3.0,0.0,3.07,0.01,1,2
III,force,on,force_mae_n,E_λ,N,mean,2.0,0.0,2.04,0.01,1,2
III,force,on,force_max_n,λ_max,N,max,110.0,,111.97,,1,2
III,force,on,break_pct,t_break,%,max,0.0,,0.0,,1,2
III,force,on,torque_mae_nm,E_τ,N·m,mean,1.0,0.0,,,1,2
III,impedance,on,position_mae_mm,E_P,mm,mean,8.25,0.0,,,1,0
III,impedance,on,force_mae_n,E_λ,N,mean,15.5,0.0,,,1,0
III,impedance,on,force_max_n,λ_max,N,max,180.0,,,,1,0
III,impedance,on,break_pct,t_break,%,max,0.25,,,,1,0
III,impedance,on,torque_mae_nm,E_τ,N·m,mean,0.5,0.0,,,1,0
IV,force,off-on,force_mae_n,ΔE_λ,N,mean difference,10.0,0.0,8.51,1.87,1,
IV,force,off-on,torque_mae_nm,ΔE_τ,N·m,mean difference,3.0,0.0,1.95,0.26,1,
"""


GOLDEN_ARMS_MARKDOWN = """\
## arms

### Across robots (E: mean ± std over runs; λ_max, t_break: max)

| robot | controller | PID | E_P (mm) | E_λ (N) | λ_max (N) | t_break (%) | E_τ (N·m) | runs ok / failed |
|---|---|---|---|---|---|---|---|---|
| panda | force | on | 2.50 ± 0.00 | 3.50 ± 0.00 | 60.00 | 0.00 | 1.25 ± 0.00 | 1 / 1 |
| iiwa14 | force | on | 1.00 ± 0.00 | 2.00 ± 0.00 | 55.00 | 0.00 | 0.75 ± 0.00 | 1 / 0 |

Runs aggregated: 2; failed (left out): 1. E_P: mean over circle-phase samples of the norm of the 2D tangential error.

Failed runs:

- panda force pid-on tilt 4.0° seed 0: policy raised
"""


GOLDEN_ARMS_CSV = """\
table,robot,controller,pid,metric,symbol,unit,aggregate,value,std,paper_value,paper_std,n_ok,n_failed
III,panda,force,on,position_mae_mm,E_P,mm,mean,2.5,0.0,3.07,0.01,1,1
III,panda,force,on,force_mae_n,E_λ,N,mean,3.5,0.0,2.04,0.01,1,1
III,panda,force,on,force_max_n,λ_max,N,max,60.0,,111.97,,1,1
III,panda,force,on,break_pct,t_break,%,max,0.0,,0.0,,1,1
III,panda,force,on,torque_mae_nm,E_τ,N·m,mean,1.25,0.0,,,1,1
III,iiwa14,force,on,position_mae_mm,E_P,mm,mean,1.0,0.0,3.07,0.01,1,0
III,iiwa14,force,on,force_mae_n,E_λ,N,mean,2.0,0.0,2.04,0.01,1,0
III,iiwa14,force,on,force_max_n,λ_max,N,max,55.0,,111.97,,1,0
III,iiwa14,force,on,break_pct,t_break,%,max,0.0,,0.0,,1,0
III,iiwa14,force,on,torque_mae_nm,E_τ,N·m,mean,0.75,0.0,,,1,0
"""



def test_markdown_csv_and_json_of_a_study_are_exactly_these():
    table = aggregate(RECS, title="probe", skipped_files=("runs/bad.json",))
    assert table.to_markdown() == GOLDEN_MARKDOWN
    assert table.to_csv().replace("\r\n", "\n") == GOLDEN_CSV
    data = table.to_dict()
    assert list(data) == ["title", "env_id", "groups", "deltas", "skipped_files", "rows"]
    assert data["title"] == "probe" and data["skipped_files"] == ["runs/bad.json"]
    assert data["rows"] == table.rows()
    first = data["groups"][0]
    assert (first["controller"], first["pid"], first["n_ok"], first["n_failed"], first["robot"]) == (
        "force", False, 2, 0, "iiwa14")
    assert {k: first["metrics"]["force_max_n"][k] for k in ("mean", "std", "max", "n")} == {
        "mean": 110.0, "std": 10.0, "max": 120.0, "n": 2}
    assert first["failures"] == []
    assert data["groups"][1]["failures"] == [
        "force pid-on tilt 0.0° seed 0: policy raised",
        "force pid-on tilt 2.0° seed 3: no metrics (episode ended before the circle phase)"]
    assert data["deltas"][0] == {"controller": "force", "metric": "force_mae_n", "mean": 10.0,
                                 "std": 0.0, "n_pairs": 1, "robot": "iiwa14"}
    text = table.to_json()
    assert text == json.dumps(data, indent=2, ensure_ascii=False) and "ΔE_λ" in text


def test_runs_across_robots_get_one_table_with_a_robot_column():
    table = aggregate(ARMS, title="arms")
    assert table.robots == ["panda", "iiwa14"]
    assert table.to_markdown() == GOLDEN_ARMS_MARKDOWN
    assert table.to_csv().replace("\r\n", "\n") == GOLDEN_ARMS_CSV
    assert table.group("force", True, "panda").n_failed == 1
    assert table.group("force", True) is table.group("force", True, "iiwa14")
    assert table.group("force", False, "panda") is None


def test_sort_records_by_robot_controller_pid_tilt_and_seed():
    from fbmpc_gym.evaluation.tables import sort_records  # noqa: PLC0415

    runs = [dict(controller=c, pid=p, tilt_deg=t, seed=s, **({"robot": r} if r else {}))
            for r, c, p, t, s in [("ur5", "b", True, 0.0, 0), (None, "b", False, 2.0, 1),
                                  (None, "a", True, -2.0, 0), (None, "a", True, 2.0, 3),
                                  (None, "a", True, 2.0, 1), ("panda", "a", False, 0.0, 0),
                                  (None, "z", False, 0.0, 0), ("ur3", "a", False, 0.0, 0),
                                  (None, "a", False, -9.0, 9)]]
    ordered = sort_records(runs, ["b", "a"], ["iiwa14", "ur5"])
    keys = [(r.get("robot", "iiwa14"), r["controller"], r["pid"], r["tilt_deg"], r["seed"]) for r in ordered]
    assert keys == [("iiwa14", "b", False, 2.0, 1), ("iiwa14", "a", False, -9.0, 9),
                    ("iiwa14", "a", True, 2.0, 1),
                    ("iiwa14", "a", True, 2.0, 3), ("iiwa14", "a", True, -2.0, 0),
                    ("iiwa14", "z", False, 0.0, 0), ("ur5", "b", True, 0.0, 0),
                    ("panda", "a", False, 0.0, 0), ("ur3", "a", False, 0.0, 0)]


def test_table_files_and_an_empty_csv(tmp_path):
    from fbmpc_gym.evaluation.tables import rows_as_csv, write_table_files  # noqa: PLC0415

    table = aggregate(RECS, title="probe")
    files = write_table_files(tmp_path, "t", table)
    assert files == [str(tmp_path / "t.md"), str(tmp_path / "t.csv"), str(tmp_path / "t.json")]
    assert (tmp_path / "t.md").read_text() == table.to_markdown()
    assert (tmp_path / "t.csv").read_bytes().decode() == table.to_csv()
    assert (tmp_path / "t.json").read_text() == table.to_json()
    assert rows_as_csv([], "table") == "table\r\n"
    assert rows_as_csv([{"a": None, "b": 1.5}], "x") == "a,b\r\n,1.5\r\n"


def test_edge_cases_of_the_outputs():
    """Only PID on (no Table II), a controller outside the paper with both settings (its
    Table IV paper cells empty), one without pairs (no std), a group whose runs all failed,
    a failed run without PID, a later controller after one with one PID setting."""
    runs = [
        record("impedance", True, 4.0, 0, 1.0, 2.0, 50.0, 0.0, 0.5),
        record("impedance", False, 0.0, 1, 2.0, 5.0, 60.0, 0.0, 0.5),  # no pair: std None
        record("hold", True, 0.0, 0, 0, 0, 0, 0, 0, status="failed"),  # no ok run
        record("classical", True, 0.0, 0, 3.0, 9.0, 70.0, 0.0, 2.0),
        record("classical", False, 0.0, 0, 4.0, 19.0, 90.0, 0.0, 4.0),
        record("classical", False, 4.0, 0, 0, 0, 0, 0, 0, status="failed"),
    ]
    table = aggregate(runs)
    assert table.title == "" and table.to_markdown().startswith("### Table II")
    deltas = {(d.controller, d.metric): d for d in table.deltas}
    assert set(deltas) == {(c, m) for c in ("impedance", "classical") for m in ("force_mae_n", "torque_mae_nm")}
    assert (deltas["impedance", "force_mae_n"].mean, deltas["impedance", "force_mae_n"].std) == (3.0, None)
    assert deltas["classical", "force_mae_n"].mean == 10.0
    md = table.to_markdown()
    assert "| ΔE_λ (N), mean ± std | 3.00 ± — | — | 10.00 ± 0.00 | 10.31 ± 6.85 |" in md
    assert "- classical pid-off tilt 4.0° seed 0: policy raised" in md
    rows = {(r["table"], r["controller"], r["metric"]): r for r in table.rows()}
    assert rows["IV", "impedance", "force_mae_n"]["paper_value"] is None
    assert rows["IV", "impedance", "force_mae_n"]["paper_std"] is None
    assert rows["IV", "classical", "force_mae_n"]["paper_value"] == 10.31
    assert rows["III", "hold", "position_mae_mm"]["value"] is None  # every run failed
    assert rows["III", "hold", "force_max_n"]["std"] is None and rows["III", "hold", "force_max_n"]["n_failed"] == 1

    only_on = aggregate([r for r in runs if r["pid"]], title="on")
    text = only_on.to_markdown()
    assert "### Table II —" not in text and "### Table III — with low-level torque PID" in text
    assert "Table IV" not in text and only_on.deltas == ()
    assert aggregate([]).to_csv() == "table\r\n"


def test_behaviour_rows_skip_only_the_metrics_a_group_lacks():
    """chatter and iterations reported, converged not: the row of iterations still comes."""
    run = record("force", True, 0.0, 0, 1.0, 2.0, 50.0, 0.0, 0.5)
    run["metrics"].update(chatter_nm=1.5, mean_iterations=4.0)
    metrics = [r["metric"] for r in aggregate([run]).rows()]
    assert metrics[-2:] == ["chatter_nm", "mean_iterations"]


def test_an_ok_run_without_a_paper_metric_is_an_error_not_a_smaller_n():
    run = record("force", True, 0.0, 0, 1.0, 2.0, 50.0, 0.0, 0.5)
    del run["metrics"]["force_max_n"]
    with pytest.raises(KeyError, match="force_max_n"):
        aggregate([run, record("force", True, 4.0, 0, 1.0, 2.0, 50.0, 0.0, 0.5)])


def test_robots_table_with_both_pid_settings_and_their_deltas():
    runs = [dict(record("force", p, 0.0, 0, 1.0, e, 50.0, 0.0, 0.5), robot="panda")
            for p, e in ((False, 7.0), (True, 2.0))]
    table = aggregate(runs)
    md = table.to_markdown()
    assert "| panda | force | off | 1.00 ± 0.00 | 7.00 ± 0.00 |" in md
    assert "| panda | force | on | 1.00 ± 0.00 | 2.00 ± 0.00 |" in md
    assert {d.robot for d in table.deltas} == {"panda"}
    assert table.deltas[0].mean == 5.0
    assert {r["robot"] for r in table.rows()} == {"panda"}


# --------------------------------------------------------------------------- sample cost
def test_the_sample_cost_row_column_and_json_entry():
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS, SampleCost  # noqa: PLC0415

    costs = {"force": TUNING_SAMPLE_COSTS["force"], "impedance": SampleCost(600_000, source="x"),
             "not in the table": SampleCost(1)}
    table = aggregate(RECS, title="probe", skipped_files=("runs/bad.json",), sample_costs=costs)
    md = table.to_markdown()
    force = TUNING_SAMPLE_COSTS["force"]
    # each table of the paper's layout ends with the row, after the runs' counts; the rest is as before
    for part in (f"| runs ok / failed | 2 / 0 |  | — |  |\n| env steps to make it | {force.label} |  | 600 k |  |\n",
                 f"| runs ok / failed | 1 / 2 |  | 1 / 0 |  |\n| env steps to make it | {force.label} |  | 600 k |  |\n"):
        assert part in md
    assert "Env steps to make it (2 ms each): the tuning (benchmarks/tune.py)" in md
    without = [line for line in md.splitlines() if "nv steps to make it" not in line]
    assert "\n".join(without).replace("\n\n\n", "\n\n") == GOLDEN_MARKDOWN.rstrip("\n")
    # CSV and JSON rows: two columns appended to every row, the rows in their order
    lines = table.to_csv().replace("\r\n", "\n").splitlines()
    assert lines[0] == GOLDEN_CSV.splitlines()[0] + ",sample_cost_env_steps,sample_cost_lower_bound"
    assert [line.rsplit(",", 2)[0] for line in lines[1:]] == GOLDEN_CSV.splitlines()[1:]
    assert lines[1].endswith(f",{force.env_steps},True") and lines[-3].endswith(",600000,False")
    data = json.loads(table.to_json())
    assert list(data) == ["title", "env_id", "groups", "deltas", "skipped_files", "rows", "sample_costs"]
    assert list(data["sample_costs"]) == ["force", "impedance"]  # the table's controllers
    assert data["sample_costs"]["force"]["env_steps"] == force.env_steps
    assert [r["env_steps"] for r in data["sample_costs"]["force"]["rounds"]][:3] == [580_000, 620_000, 525_000]
    assert data["sample_costs"]["impedance"] == {"env_steps": 600_000, "lower_bound": False,
                                                 "source": "x", "rounds": []}


def test_a_controller_without_a_known_cost_gets_a_dash():
    table = aggregate(RECS, sample_costs={"force": None})
    assert "| env steps to make it | — |  | — |  |" in table.to_markdown()
    row = table.rows()[0]
    assert (row["sample_cost_env_steps"], row["sample_cost_lower_bound"]) == (None, None)
    assert json.loads(table.to_json())["sample_costs"] == {"force": None, "impedance": None}
    assert "sample_cost_env_steps" not in aggregate(RECS).rows()[0]  # not given: not there
    with pytest.raises(TypeError, match="sample_costs must map controller names to SampleCost or None"):
        aggregate(RECS, sample_costs={"force": 3_000_000})


def test_the_table_across_robots_gets_a_sample_cost_column():
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS  # noqa: PLC0415

    md = aggregate(ARMS, title="arms", sample_costs=TUNING_SAMPLE_COSTS).to_markdown()
    assert "| E_τ (N·m) | runs ok / failed | env steps to make it |\n|---|---|---|---|---|---|---|---|---|---|\n" in md
    label = TUNING_SAMPLE_COSTS["force"].label
    assert f"| panda | force | on | 2.50 ± 0.00 | 3.50 ± 0.00 | 60.00 | 0.00 | 1.25 ± 0.00 | 1 / 1 | {label} |" in md
