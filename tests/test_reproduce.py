"""`roa-gym reproduce`: the table's shape, its figures, its numbers against independent truths, and merging runs."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import run_main

from roa_gym import reproduce
from roa_gym.systems import YIN_LMI_P

#: a budget below --quick's, for the tests about a row's table, files or resumption rather than its numbers
SMALL = {"restarts": 0, "steps": 2, "rtol": 0.25, "n_check": 0, "probes": 2, "patience": 1, "invariant": False}


def test_select_names_and_errors():
    assert reproduce.select() == list(reproduce.EXPERIMENTS)
    assert reproduce.select(["convergence", "yin-l2"]) == ["yin-l2", "convergence"]  # table order, not given order
    assert "cubic-10000" not in reproduce.select(skip=["cubic-10000"])
    with pytest.raises(reproduce.ReproduceError, match=r"expected --only names among .*actual value: 'yin'"):
        reproduce.select(["yin"])
    with pytest.raises(reproduce.ReproduceError, match="none left"):
        reproduce.select(["cubic"], ["cubic"])
    # every experiment has a runner, a title, the paper's claim with its section, and both budgets
    for name in reproduce.EXPERIMENTS:
        assert callable(reproduce.RUNNERS[name]) and reproduce.TITLES[name]
        assert reproduce.PAPER[name]["claim"] and reproduce.PAPER[name]["source"]
        assert set(reproduce.BUDGETS[name]) == {"quick", "full"}


def test_budgets_are_data_read_once_into_shared_sets():
    """budgets.toml holds both modes of every experiment; "@NAME" entries are one shared dict, as the code used."""
    from roa_gym.reproduce import budgets

    again, sets, large = budgets.load_budgets()
    assert again == reproduce.BUDGETS and large == reproduce.CUBIC_LARGE == {"restarts": 0, "probes": 0, "steps": 10}
    b = reproduce.BUDGETS
    assert b["cartpole-balance"]["quick"]["state"] is b["pendulum-pixels"]["quick"]["state_estimate"] is \
        reproduce._STATE_QUICK
    assert b["cartpole-double"]["full"]["pixels"] is b["pendulum-pixels"]["full"]["estimate"] is reproduce._PIXEL_FULL
    assert reproduce._PIXEL_QUICK == {"restarts": 0, "steps": 2, "rtol": 0.25, "n_check": 4, "probes": 4,
                                      "patience": 1, "invariant": False}
    assert list(b["yin-l2"]["quick"]) == ["estimate", "grid"] and b["yin-l2"]["quick"]["estimate"]["rtol"] == 5e-3
    assert b["cubic"]["full"]["ns"] == [2, 5, 10, 20, 50, 100, 500, 1000] and b["cubic-10000"]["full"] == {"n": 10000}


def test_importing_the_package_for_the_names_does_not_import_torch():
    """The CLI's parser imports EXPERIMENTS: the package loads its heavy modules on first use only."""
    code = ("import sys; from roa_gym.reproduce import EXPERIMENTS, BUDGETS, TITLES; "
            "assert 'torch' not in sys.modules, 'torch'; from roa_gym.reproduce import run_reproduction, _cubic_case")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_refuses_unknown_name_in_one_line(tmp_path, capsys):
    r = run_main(["reproduce", "--only", "pendulum", "--out", str(tmp_path)], capsys)  # in process: a refusal only
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "expected --only names among" in lines[0] and "'pendulum'" in lines[0]
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
def test_quick_subset_table_figures_and_merge(tmp_path, monkeypatch, capsys):
    """--quick for the cheap experiments: one row per experiment with every column, each figure on disk, the
    numbers against truths computed here, then a second run (the CLI) that keeps the first run's rows."""
    from roa_gym import plots

    titles: dict[str, str] = {}
    save = plots._save

    def keep_titles(fig, path):
        sup = fig._suptitle.get_text() if fig._suptitle is not None else ""
        titles[os.path.basename(path)] = " ".join([sup] + [ax.get_title() for ax in fig.axes])
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep_titles)
    # cartpole-double is here for its table (both agents, both metrics, the pixel agent's action repeat), not its
    # numbers: a smaller budget than --quick's (its pixel rollouts render every frame: 180 s at --quick's); the pixel
    # agent's failing set reaches near x_e, so its bisection would go on descending towards radius 0 (60 levels of
    # rendered rollouts): one level bounds r_hi, its warm starts alone (no probes, no gradient steps: each row
    # renders 50 frames). The state agent's search starts at r_max = 0.1, not the box's 1.16: each level is a few
    # sequential batches of 200-step rollouts, and 9 levels descended from 1.16 to its first failure near 0.05 (33
    # batches, 19 now)
    monkeypatch.setitem(reproduce.BUDGETS["cartpole-double"], "quick",
                        {"state": {**SMALL, "r_max": 0.1},
                         "pixels": {**SMALL, "steps": 0, "probes": 0, "max_levels": 1}})
    # yin-l2 keeps its 121^2 grid truth (the figure title says so) and is checked against it to 5%: a PGD budget
    # below --quick's (one restart of 2 steps, rtol 2e-2, 50 check points, no invariant-set search) still brackets
    # the radius to 2% (the same brackets as at 6 steps: [1.146, 1.16] and [1.969, 1.988]; its failing levels fail
    # at the probes, the clean ones took 5-6 gradient passes of T = 500 each: 42 passes, 14 now); convergence keeps
    # every T and checks the first iterate, so 5 iterations, not 25
    monkeypatch.setitem(reproduce.BUDGETS["yin-l2"], "quick", {
        **reproduce.BUDGETS["yin-l2"]["quick"],
        "estimate": {"restarts": 1, "steps": 2, "rtol": 2e-2, "n_check": 50, "invariant": False}})
    monkeypatch.setitem(reproduce.BUDGETS["convergence"], "quick",
                        {**reproduce.BUDGETS["convergence"]["quick"], "steps": 5})
    conv_steps = reproduce.BUDGETS["convergence"]["quick"]["steps"]
    out = tmp_path / "paper"
    payload = reproduce.run_reproduction(quick=True, only=["yin-l2", "cartpole-double", "convergence"], out=out)
    md = (out / "results" / "paper.md").read_text()
    data = json.loads((out / "results" / "paper.json").read_text())
    assert list(data["rows"]) == list(payload["rows"]) and data["runs"][-1]["id"] == payload["runs"][-1]["id"]
    assert list(data["rows"]) == ["yin-l2", "cartpole-double", "convergence"]
    table = reproduce.table_rows(data)
    assert len(table) == 3 and all(list(r) == list(reproduce.COLUMNS) for r in table)
    head = "| " + " | ".join(reproduce.COLUMNS) + " |"
    body = md.split(head)[1].split("\n\n")[0].strip().splitlines()
    assert len(body) == 1 + 3  # the separator, then one line per experiment
    assert all(line.count(" | ") == len(reproduce.COLUMNS) - 1 for line in body[1:])
    for name, row in data["rows"].items():
        assert row["mode"] == "quick" and row["wall_s"] > 0 and row["rollouts"] > 0, name
        for f in row["figures"]:
            assert (out / "results" / f).resolve().is_file(), f
            assert f"({f})" in md
    assert [len(data["rows"][k]["figures"]) for k in data["rows"]] == [1, 0, 1]
    # a quick run's figures say so in their titles, with the grid truth's size where there is one
    assert "quick budget; grid truth 121x121" in titles["fig3-left-yin.png"]
    assert f"quick budget: {conv_steps} iterations" in titles["appendix-b-convergence-yin.png"]
    # the header: when, where, which budget, how to regenerate
    run = data["runs"][-1]
    assert run["mode"] == "quick" and run["cpus"] == os.cpu_count() and run["finished"]
    assert "Quick budget" in md and run["machine"] in md and "Regenerate: `roa-gym reproduce --quick`" in md
    # yin-l2: the PGD ball against the grid's largest failure-free ball, areas from the published P
    y = data["rows"]["yin-l2"]["data"]
    r_ball, r_ell = y["ball"]["radius"], y["ellipse"]["radius"]
    # the grid's largest ball crosses no failing cell of the drawn grid (up to half a cell below the distance to the
    # nearest failing grid point): the estimate lies just above it
    assert y["grid"]["r_ball"] <= r_ball and r_ball == pytest.approx(y["grid"]["r_ball"], rel=0.05)
    assert r_ell >= 1.0 and y["contains_lmi"]["ellipse"]  # the LMI ellipse is an inner estimate
    assert y["grid"]["lmi_points_failing"] == 0 and y["grid"]["lmi_points"] > 100
    P = np.asarray(YIN_LMI_P)
    assert y["ratio_to_lmi"]["ball"] == pytest.approx(r_ball**2 * math.sqrt(np.linalg.det(P)), rel=1e-9)
    assert y["ratio_to_lmi"]["ellipse"] == pytest.approx(r_ell**2, rel=1e-9)
    # cartpole-double: the state agent and the pixel agent in both metrics, the pixel one at its action repeat
    c = data["rows"]["cartpole-double"]
    assert [(r["obs"], r["metric"], r["T"]) for r in c["data"]["rows"]] == [
        ("state", "I", 200), ("state", "task", 200), ("pixels", "I", 50), ("pixels", "task", 50)]
    assert "pixels: r = " in c["ours"] and "paper 0.077" in c["ours"] and "no agent" not in c["flags"]
    for row in c["data"]["rows"]:  # each bracket is ordered; the state agent's rollout from x_e converges
        assert 0 <= row["radius"] <= row["r_hi"] and row["loss_at_xe"] >= 0
        assert row["tail_at_xe"] >= row["loss_at_xe"] and row["settle_steps"] == -(-row["T"] // 10)  # T is in it
        if row["obs"] == "state":
            assert row["loss_at_xe"] <= 0.1 and row["radius"] > 0
    # convergence: the boundary update crosses delta at once at every T
    conv = data["rows"]["convergence"]["data"]["first_above_delta"]
    assert all(v is not None and v <= 1 for v in conv["boundary"].values())
    # a second run adds its row and keeps the others (same budget); the figure of the cubic rows is drawn
    capsys.readouterr()
    r = run_main(["reproduce", "--quick", "--only", "cubic-10000", "--out", str(out), "--quiet"], capsys)  # in process
    assert r.returncode == 0, r.stderr
    assert "cubic-10000: n = 500: r_hat / r* = " in r.stdout
    data2 = json.loads((out / "results" / "paper.json").read_text())
    assert list(data2["rows"]) == ["yin-l2", "cartpole-double", "cubic-10000", "convergence"]
    assert data2["rows"]["yin-l2"] == data["rows"]["yin-l2"] and len(data2["runs"]) == 2
    cub = data2["rows"]["cubic-10000"]
    assert abs(cub["data"]["cases"][0]["ratio"] - 1) <= 0.01  # r* = lambda_max(M)^(-1/2), known
    assert "quick: n = 500 stands in for 10,000" in cub["flags"]
    assert (out / "figures" / "paper" / "fig5-cubic.png").is_file()
    assert "--only cubic-10000" in (out / "results" / "paper.md").read_text()


@pytest.mark.slow
def test_two_runs_into_one_folder_at_once_keep_both_rows(tmp_path, monkeypatch):
    """Run B starts and finishes inside run A (A's log line before its experiment starts B): A read paper.json
    before B wrote it, and A's write must still keep B's row and B's run record."""
    # the rows' numbers are not what this checks: budgets below --quick's
    monkeypatch.setitem(reproduce.BUDGETS["cubic-10000"], "quick", {"n": 50})
    monkeypatch.setitem(reproduce.BUDGETS["convergence"], "quick", {"horizons": [50, 150], "steps": 5})
    out = tmp_path / "paper"
    inner: dict = {}

    def log_a(msg: str) -> None:
        if msg.startswith("roa-gym reproduce: convergence") and not inner:
            inner.update(reproduce.run_reproduction(quick=True, only=["cubic-10000"], out=out))

    a = reproduce.run_reproduction(quick=True, only=["convergence"], out=out, log=log_a)
    data = json.loads((out / "results" / "paper.json").read_text())
    assert list(data["rows"]) == ["cubic-10000", "convergence"] == list(a["rows"])
    assert data["rows"]["cubic-10000"] == json.loads(json.dumps(inner["rows"]["cubic-10000"]))
    assert [r["id"] for r in data["runs"]] == [inner["runs"][-1]["id"], a["runs"][-1]["id"]]
    assert all(r["finished"] for r in data["runs"])
    md = (out / "results" / "paper.md").read_text()
    assert "--only cubic-10000" in md and "--only convergence" in md


@pytest.mark.slow
def test_cubic_resumes_the_cases_an_interrupted_run_finished(tmp_path, monkeypatch):
    """A killed `reproduce --only cubic` leaves its finished cases in partial/; the next run reuses them (their
    own times kept), says so in the row, and removes the file once the row is written."""
    # one n, three seeds: two cases in partial/ (one before the torn line, one after), one computed by the run; each
    # case is an estimator-default estimate, and n = 4's three took 588 rollout batches where n = 2 and 5 at two
    # seeds each took 1271 (counted): what is kept is told apart by seed here, as it would be by n
    monkeypatch.setitem(reproduce.BUDGETS["cubic"], "quick", {"ns": [4], "M": 3, "modes": ["fd-forward"]})
    out = tmp_path / "paper"
    ctx = reproduce.Context(mode="quick", root=out)
    first = reproduce._cubic_case(4, "fd-forward", 0)  # what the interrupted run had finished
    first["wall_s"] = 4321.0  # marks the reused case apart from a recomputed one
    reproduce._append_partial(ctx.partial("cubic"), first)
    with open(ctx.partial("cubic"), "a") as f:
        f.write('{"n": 4, "mode": "fd-forw')  # the line the kill tore
    second = reproduce._cubic_case(4, "fd-forward", 1)
    reproduce._append_partial(ctx.partial("cubic"), second)  # a run after the torn line: its case stays whole
    assert [c["seed"] for c in reproduce._read_partial(ctx.partial("cubic"))] == [0, 1]
    data = reproduce.run_reproduction(quick=True, only=["cubic"], out=out)
    row = data["rows"]["cubic"]
    cases = row["data"]["cases"]
    b = reproduce.BUDGETS["cubic"]["quick"]
    assert len(cases) == len(b["ns"]) * len(b["modes"]) * b["M"]
    reused = [c for c in cases if (c["n"], c["mode"], c["seed"]) == (4, "fd-forward", 0)]
    assert len(reused) == 1 and reused[0]["wall_s"] == 4321.0
    assert all(c["wall_s"] < 4321.0 for c in cases if c is not reused[0])
    assert f"2 of {len(cases)} cases resumed from an interrupted run" in row["settings"]
    assert not ctx.partial("cubic").exists()


@pytest.mark.slow
def test_a_cartpole_row_resumes_the_estimates_an_interrupted_run_finished(tmp_path, monkeypatch):
    """Each finished (agent, C) estimate lands in partial/ at once; a rerun reuses it (same radius, its own
    wall time) and says so in the row's settings."""
    # what is resumed, not the numbers: a state budget below --quick's (three estimates of 200-step rollouts), one
    # bisection level each (each level is a few sequential batches of 200-step rollouts)
    monkeypatch.setitem(reproduce.BUDGETS["cartpole-balance"], "quick",
                        {**reproduce.BUDGETS["cartpole-balance"]["quick"], "state": {**SMALL, "max_levels": 1}})
    ctx = reproduce.Context(mode="quick", root=tmp_path)
    case = [("state SAC", "sac-cartpole-balance-state", "cartpole-balance-state")]
    first = reproduce._cartpole(ctx, "cartpole-balance", case)
    lines = reproduce._read_partial(ctx.partial("cartpole-balance"))
    assert len(lines) == 2 and first["resumed"] == (0, 2)
    lines[0]["estimate"]["wall_s"] = 4321.0  # marks the kept estimate apart from a recomputed one
    ctx.partial("cartpole-balance").write_text("".join(json.dumps(c) + "\n" for c in lines[:1]))
    again = reproduce._cartpole(ctx, "cartpole-balance", case)
    assert again["resumed"] == (1, 2)
    by_c = {r["metric"]: r for r in again["rows"]}
    assert by_c["I"]["wall_s"] == 4321.0 and by_c["task"]["wall_s"] < 4321.0
    assert [r["radius"] for r in again["rows"]] == [r["radius"] for r in first["rows"]]  # same seed, same budget
    assert by_c["I"]["loss_at_xe"] == first["rows"][0]["loss_at_xe"]
    assert by_c["I"]["tail_at_xe"] == first["rows"][0]["tail_at_xe"]
    row = reproduce._cartpole_row(ctx, "cartpole-balance", again, {"state": 0.181})
    assert "1 of 2 estimates resumed from an interrupted run" in row["settings"]
    # a record kept by a run from before the window's maximum was recorded: its estimate is kept, the rollout from
    # x_e made again
    lines = reproduce._read_partial(ctx.partial("cartpole-balance"))
    del lines[0]["tail_at_xe"]
    ctx.partial("cartpole-balance").write_text("".join(json.dumps(c) + "\n" for c in lines))
    third = reproduce._cartpole(ctx, "cartpole-balance", case)
    assert third["resumed"] == (2, 2) and [r["wall_s"] for r in third["rows"]] == [r["wall_s"] for r in again["rows"]]
    assert [(r["loss_at_xe"], r["tail_at_xe"]) for r in third["rows"]] == [
        (r["loss_at_xe"], r["tail_at_xe"]) for r in first["rows"]]


@pytest.mark.slow
def test_a_cartpole_estimate_the_other_cs_counterexample_refutes_is_rerun_below_it(tmp_path, monkeypatch):
    """The task-C estimate of an interrupted run is kept with a ball that holds the C = I estimate's counterexample
    (its r_lo raised past it: a stand-in for a search that missed it); the next run finds the refutation, reruns that
    estimate warm-started from the C = I one, ends below the counterexample, says so, and keeps the rerun in
    partial/ under its own key."""
    from roa_gym.specs import norm
    from roa_gym.tasks import load_task

    monkeypatch.setitem(reproduce.BUDGETS["cartpole-balance"], "quick",
                        {**reproduce.BUDGETS["cartpole-balance"]["quick"], "state": {**SMALL, "max_levels": 1}})
    ctx = reproduce.Context(mode="quick", root=tmp_path)
    case = [("state SAC", "sac-cartpole-balance-state", "cartpole-balance-state")]
    reproduce._cartpole(ctx, "cartpole-balance", case)
    lines = reproduce._read_partial(ctx.partial("cartpole-balance"))
    spec = load_task("cartpole-balance-state").spec
    cx = np.asarray(lines[0]["estimate"]["counterexample"])  # C = I's failing start
    n = float(norm(spec.default_C() @ spec.diff(cx), 2))  # its norm in the task's C
    e = lines[1]["estimate"]
    e.update(radius=1.5 * n, r_lo=1.5 * n, r_hi=2 * n)
    ctx.partial("cartpole-balance").write_text("".join(json.dumps(c) + "\n" for c in lines))
    again = reproduce._cartpole(ctx, "cartpole-balance", case)
    row = next(r for r in again["rows"] if r["metric"] == "task")
    assert row["rerun"]["first"]["r_lo"] == 1.5 * n and f"of norm {n:.4g} here" in row["rerun"]["why"]
    assert row["r_lo"] < n and row["r_hi"] <= n * (1 + 1e-9), (row["r_lo"], row["r_hi"], n)
    assert "rerun" not in next(r for r in again["rows"] if r["metric"] == "I")
    kept = reproduce._read_partial(ctx.partial("cartpole-balance"))
    assert len(kept) == 3 and "reconciled" in kept[2]["key"]


@pytest.mark.slow
def test_the_verdict_seeds_draw_the_c_i_estimate_again_and_resume(tmp_path, monkeypatch):
    """Under ``verdict_seeds`` a controller's C = I estimate is drawn again under the next estimate seeds: each draw
    lands in partial/ (its seed in the key), the row keeps every draw, the settings say so, and a rerun resumes all."""
    monkeypatch.setitem(reproduce.BUDGETS["cartpole-balance"], "quick",
                        {**reproduce.BUDGETS["cartpole-balance"]["quick"], "state": {**SMALL, "max_levels": 1},
                         "verdict_seeds": 2})
    ctx = reproduce.Context(mode="quick", root=tmp_path)
    case = [("state SAC", "sac-cartpole-balance-state", "cartpole-balance-state")]
    first = reproduce._cartpole(ctx, "cartpole-balance", case)
    lines = reproduce._read_partial(ctx.partial("cartpole-balance"))
    assert len(lines) == 3 and first["resumed"] == (0, 3)
    assert sorted(json.loads(c["key"])[5] for c in lines) == [0, 0, 1]  # seed 0 in both C, seed 1 in C = I
    row_i = next(r for r in first["rows"] if r["metric"] == "I")
    assert [s["seed"] for s in row_i["seeds"]] == [0, 1] and row_i["seeds"][0]["radius"] == row_i["radius"]
    assert first["rollouts"] == sum(r["n_rollouts"] for r in first["rows"]) + row_i["seeds"][1]["n_rollouts"] + 1
    row = reproduce._cartpole_row(ctx, "cartpole-balance", first, {"state": 0.181})
    assert "C = I also under estimate seeds 1..1 (the verdict's draws)" in row["settings"]
    assert any(d.startswith("- state SAC, C = I, by estimate seed") and "seed 1 r = " in d for d in row["details"])
    again = reproduce._cartpole(ctx, "cartpole-balance", case)
    assert again["resumed"] == (3, 3)
    assert [s["radius"] for s in next(r for r in again["rows"] if r["metric"] == "I")["seeds"]] == [
        s["radius"] for s in row_i["seeds"]]


def test_the_cartpole_row_reads_images_against_states_only_where_both_agents_settle():
    """The verdict on the paper's claim (the image-based agent's ROA as large as the state agent's, or larger) comes
    from the run's C = I rows, and is withheld, saying why, where an agent has not settled at x_e within T: where its
    loss from x_e is above SETTLED_SHARE of delta at any of the last k steps, though near x_e at T itself."""
    from roa_gym.reproduce.cartpole import SETTLED_SHARE, _ours

    def row(obs, metric, radius, loss):
        return {"obs": obs, "metric": metric, "radius": radius, "loss_at_xe": loss, "tail_at_xe": loss,
                "settle_steps": 20}

    paper = {"state": 0.181, "pixels": 0.283}
    settled = {"rows": [row("state", "I", 0.2, 1e-3), row("state", "task", 0.07, 1e-3),
                        row("pixels", "I", 0.25, 3e-4), row("pixels", "task", 0.01, 3e-4)], "missing": []}
    text = _ours(settled, paper)
    assert "1.25x the state agent's (as large as the state agent's or larger), as the paper finds (1.56x)" in text
    settled["rows"][2]["radius"] = 0.1
    assert "0.50x the state agent's (smaller than the state agent's), unlike the paper's (1.56x)" in _ours(settled,
                                                                                                        paper)
    for r in settled["rows"][2:]:  # a jitter about x_e: near it at T, away at an earlier step of the last k
        r["tail_at_xe"] = 0.3 * 0.1
    assert 0.3 > SETTLED_SHARE
    text = _ours(settled, paper)
    assert "no verdict, the pixels agent has not settled within T" in text and "x the state agent's" not in text
    assert "pixels: r = 0.1 in C = I (paper 0.283), 0.01 in the task's C (L(x_e) up to 0.03 over the last 20 " in text
    assert "Images against states" not in _ours({"rows": settled["rows"][:2], "missing": []}, {"state": 0.181})

    # under several estimate seeds the verdict reads each agent's smallest C = I radius, and says where the single
    # draws disagree on it
    def seeds(*radii):
        return [{"seed": k, "radius": r, "r_lo": r, "r_hi": r + 0.01, "flags": []} for k, r in enumerate(radii)]

    for r in settled["rows"][2:]:
        r["tail_at_xe"] = 3e-4
    settled["rows"][0]["seeds"], settled["rows"][2]["seeds"] = seeds(0.2, 0.19, 0.22), seeds(0.25, 0.17, 0.21)
    text = _ours(settled, paper)
    assert ("each agent's smallest C = I radius over estimate seeds 0, 1, 2 (pixels 0.25, 0.17, 0.21; state 0.2, "
            "0.19, 0.22): the pixel agent's radius is 0.89x the state agent's (smaller than the state agent's), unlike "
            "the paper's (1.56x); seed by seed 1.25x, 0.89x, 0.95x: single draws disagree on the verdict") in text
    settled["rows"][2]["seeds"] = seeds(0.25, 0.2, 0.23)
    text = _ours(settled, paper)
    assert "is 1.05x the state agent's (as large" in text and "seed by seed 1.25x, 1.05x, 1.05x" in text
    assert "disagree" not in text
    from roa_gym.reproduce.cartpole import _seeds_disagree

    assert _seeds_disagree(settled["rows"][0]) and not _seeds_disagree({"seeds": seeds(0.2, 0.205)})


@pytest.mark.slow
def test_the_pixel_pendulum_row_resumes_each_pixel_estimate_and_grid(tmp_path, monkeypatch):
    """Each pixel agent's estimate and grid truth land in partial/ as they finish; a rerun reuses what is there
    (the kept estimate, not a recomputed one), recomputes the rest, draws the same figures and says so."""
    # what is resumed, not the numbers: a budget below --quick's (every pixel rollout renders each frame)
    # (one bisection level per pixel estimate and no gradient steps: without a cap the student's took 32 rendered
    # rollouts; T = 10: a rendered row costs its reset and T frames. 95 rendered rows of T = 20 at two levels, 63 of
    # T = 10 now)
    small = {**SMALL, "steps": 1}
    monkeypatch.setitem(reproduce.BUDGETS["pendulum-pixels"], "quick",
                        {"horizon": 10, "estimate": {**small, "steps": 0, "max_levels": 1}, "state_estimate": small,
                         "grid": 3, "n_traj": 1})
    ctx = reproduce.Context(mode="quick", root=tmp_path, pixel_grid=3)
    first = reproduce.exp_pendulum_pixels(ctx)
    lines = reproduce._read_partial(ctx.partial("pendulum-pixels"))
    n_pixel = len([r for r in first["data"]["rows"] if "pixels" in r["agent"]])
    assert n_pixel >= 1 and len(lines) == 2 * n_pixel  # an estimate and a grid per pixel agent
    assert [json.loads(c["key"])[-1] for c in lines[:1]] == ["estimate"] and "grid" in lines[1]
    lines[0]["estimate"]["n_rollouts"] = 4321  # marks the kept estimate apart from a recomputed one
    ctx.partial("pendulum-pixels").write_text("".join(json.dumps(c) + "\n" for c in lines[:2]))  # the student's
    again = reproduce.exp_pendulum_pixels(ctx)
    student = again["data"]["rows"][-n_pixel]
    assert student["rollouts"] == 4321 and student["agent"] == first["data"]["rows"][-n_pixel]["agent"]
    assert [r["radius"] for r in again["data"]["rows"]] == [r["radius"] for r in first["data"]["rows"]]
    assert [r["truth_area"] for r in again["data"]["rows"]] == [r["truth_area"] for r in first["data"]["rows"]]
    assert f"2 of {2 * n_pixel} pixel estimates and grids resumed from an interrupted run" in again["settings"]
    assert len(again["figures"]) == len(first["figures"]) and all(f.is_file() for f in again["figures"])


def test_the_cpu_time_of_a_row_counts_its_finished_worker_processes():
    """`--workers N` does a pixel experiment's rollouts in child processes; their CPU time counts once they end."""
    from roa_gym.reproduce import _cpu_time

    c0 = _cpu_time()
    burn = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.5: pass"
    subprocess.run([sys.executable, "-c", burn], check=True)
    assert _cpu_time() - c0 >= 0.4
