"""``vlar report``: Markdown tables, plots and sweeps over real evaluation runs."""

from __future__ import annotations

import json
import re
import shutil

import pytest
from PIL import Image
from vlar_torchrl.envs import MetaWorldConfig

from vlar_torchrl.cli import main
from vlar_torchrl.evaluation import EvalConfig, ReportConfig, evaluate, write_report
from vlar_torchrl.evaluation.compare import paired_outcomes

DRIFTS = (0.0, 0.05, 0.15)


def _eval(out, policy="drifting-expert", args="{}", **kw):
    kw = {"suite": "reach,push", "episodes": 2, "num_envs": 2, **kw}
    cfg = EvalConfig(
        policy=policy,
        policy_args=args,
        log_images=False,
        out=out,
        env=MetaWorldConfig(image_size=32, max_steps=60, render=False),
        **kw,
    )
    return evaluate(cfg, progress=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Real runs: three drifting experts that differ only in their position drift, the
    scripted expert, and an expert run of other tasks and seeds."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for d in DRIFTS:
        out[f"drift-{d}"] = root / f"drift-{d}"
        _eval(out[f"drift-{d}"], args=json.dumps({"position_drift": d}))
    out["expert"] = root / "expert"
    _eval(out["expert"], policy="expert")
    out["reach100"] = root / "reach100"
    _eval(out["reach100"], policy="expert", suite="reach", episodes=1, seed=100, num_envs=1)
    return out


def _cell(block):
    """The cell the report must show for a block of results.json."""
    s, n = block["successes"], block["episodes"]
    lo, hi = block["ci95"]
    return f"{100 * s / n:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] ({s}/{n})"


def _table(md: str, *header: str) -> dict[str, list[str]]:
    """The Markdown table whose header starts with ``header``: cells by row label."""
    lines = md.splitlines()
    prefix = "| " + " | ".join(header) + " |"
    start = next(i for i, line in enumerate(lines) if line.startswith(prefix))
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        rows[cells[0]] = cells[1:]
    return rows


def _results(path):
    return json.loads((path / "results.json").read_text())


def _png(path):
    assert path.is_file() and path.stat().st_size > 0, path
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size[0] > 100 and image.size[1] > 100
        return image.size


def test_one_varying_setting_gives_tables_and_a_sweep(runs, tmp_path):
    names = [f"drift-{d}" for d in DRIFTS]
    out = tmp_path / "report"
    info = write_report(ReportConfig(runs=[runs[n] for n in names], out=out, title="Drift"))
    assert info["varying"] == ["policy_args.position_drift"]
    md = (out / "report.md").read_text()
    assert md.startswith("# Drift\n")
    assert "vlar report " + " ".join(str(runs[n]) for n in names) in md

    # the success table is results.json, cell for cell
    table = _table(md, "task")
    results = {n: _results(runs[n]) for n in names}
    for task in ("reach-v3", "push-v3"):
        assert table[task] == [_cell(results[n]["tasks"][task]) for n in names]
    assert table["overall"] == [_cell(results[n]["overall"]) for n in names]
    for cell, n in zip(table["overall"], names):
        rate, lo, hi, s, e = re.fullmatch(r"(.+)% \[(.+), (.+)\] \((\d+)/(\d+)\)", cell).groups()
        assert (int(s), int(e)) == (results[n]["overall"]["successes"], 4)
        assert float(lo) == pytest.approx(100 * results[n]["overall"]["ci95"][0], abs=0.05)
    # per difficulty suite: reach is "easy", push "hard" in Meta-World's groups
    assert table["easy (1 task)"] == table["reach-v3"]
    assert table["hard (1 task)"] == table["push-v3"]
    assert info["table"].splitlines()[0].split() == ["task", *names]

    # paired against the baseline (the first run), as compare.paired_outcomes counts them
    data = json.loads((out / "report.json").read_text())
    for n in names[1:]:
        expected = paired_outcomes(runs[names[0]], runs[n])
        assert data["paired"][n]["overall"] == expected
        row = _table(md, "run", "pairs")[n]
        assert row[:3] == [str(expected["pairs"]), str(expected["fixed"]), str(expected["broken"])]

    # the sweep: numeric, one point per drift, each the run's overall success
    sweep = data["sweep"]
    assert sweep["key"] == "policy_args.position_drift" and sweep["numeric"]
    assert [p["value"] for p in sweep["points"]] == list(DRIFTS)
    for p, n in zip(sweep["points"], names):
        assert p["runs"] == [n] and p["overall"]["successes"] == results[n]["overall"]["successes"]
    files = {p.name for p in out.iterdir()}
    assert files == {
        "report.md",
        "report.json",
        "report_config.json",
        "success_by_task.png",
        "sweep_policy_args.position_drift.png",
        "heatmap_policy_args.position_drift.png",
    }
    for name in files - {"report.md", "report.json", "report_config.json"}:
        _png(out / name)
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert set(links) == {f for f in files if f.endswith(".png")}  # relative, all embedded
    saved = json.loads((out / "report_config.json").read_text())
    assert saved["runs"] == [str(runs[n]) for n in names] and saved["title"] == "Drift"


def test_two_varying_settings_give_a_pair_heatmap(runs, tmp_path):
    out = tmp_path / "report"
    cfg = ReportConfig(
        runs=[runs["drift-0.0"], runs["drift-0.05"], runs["expert"]],
        out=out,
        names=["weak", "weaker", "expert"],
        baseline=2,
    )
    info = write_report(cfg)
    assert info["varying"] == ["policy", "policy_args.position_drift"]
    name = "heatmap_policy__policy_args.position_drift.png"
    _png(out / name)
    assert not list(out.glob("sweep_*.png"))
    md = (out / "report.md").read_text()
    assert f"]({name})" in md and "## Paired outcomes against expert" in md
    grid = json.loads((out / "report.json").read_text())["pair_grid"]
    assert grid["rows"] == ["drifting-expert", "expert"]
    assert grid["cols"] == ["0.0", "0.05", "(unset)"]
    cells = grid["overall"]
    assert cells[0][0]["successes"] == _results(runs["drift-0.0"])["overall"]["successes"]
    assert cells[0][1]["successes"] == _results(runs["drift-0.05"])["overall"]["successes"]
    assert cells[1][2]["successes"] == _results(runs["expert"])["overall"]["successes"]
    assert cells[0][2] is None and cells[1][0] is None
    rows = _table(md, "policy \\ policy_args.position_drift")
    assert rows["expert"] == ["-", "-", _cell(_results(runs["expert"])["overall"])]


def test_many_settings_and_other_tasks(runs, tmp_path):
    out = tmp_path / "report"
    write_report(ReportConfig(runs=[runs["drift-0.0"], runs["reach100"], runs["expert"]], out=out))
    md = (out / "report.md").read_text()
    assert (
        "differ in 5 settings (`episodes`, `policy`, `policy_args.position_drift`, `seed`, "
        "`suite`), so there is no sweep plot" in md
    )
    assert {p.name for p in out.glob("*.png")} == {"success_by_task.png"}
    table = _table(md, "task")
    assert table["push-v3"][1] == "-"  # reach100 ran no push episode
    assert table["reach-v3"][1] == _cell(_results(runs["reach100"])["tasks"]["reach-v3"])
    assert "reach100: not paired" in md and "same --seed" in md
    assert "| expert | 4 |" in md  # the expert run is paired on all 4 episodes


def test_crashed_episodes_are_shown_and_not_paired(runs, tmp_path):
    crash = tmp_path / "crash"
    # tests/crash_policy.py: the expert, raising on layout 1 (every attempt fails)
    _eval(crash, "crash_policy:make_policy", '{"raise_seed": 1}', backend="process", workers=1)
    results = _results(crash)
    assert results["overall"]["errors"] == 2  # layout 1 of each task
    out = tmp_path / "report"
    write_report(ReportConfig(runs=[runs["expert"], crash], out=out))
    md = (out / "report.md").read_text()
    assert _table(md, "run", "folder")["crash"][-1] == "2"  # the runs table's errors column
    assert _table(md, "task")["overall"][1] == _cell(results["overall"]) + ", 2 errors"
    assert _table(md, "task")["reach-v3"][1].endswith(", 1 error")
    paired = json.loads((out / "report.json").read_text())["paired"]["crash"]
    assert paired["overall"]["pairs"] == 2 and paired["errors_left_out"] == 2
    # comparison.txt's pairing leaves the crashed layouts out too: the same counts
    assert paired_outcomes(runs["expert"], crash) == paired["overall"]
    row = _table(md, "run", "pairs")["crash"]
    assert row[:3] == [str(paired["overall"][k]) for k in ("pairs", "fixed", "broken")]


def test_bad_inputs_are_refused(runs, tmp_path):
    run = [runs["drift-0.0"], runs["expert"]]
    with pytest.raises(ValueError, match="--names has 1 label"):
        write_report(ReportConfig(runs=run, out=tmp_path / "r", names=["a"]))
    with pytest.raises(ValueError, match="--baseline 2 is out of range"):
        write_report(ReportConfig(runs=run, out=tmp_path / "r", baseline=2))
    with pytest.raises(ValueError, match="labelled 'a'"):
        write_report(ReportConfig(runs=run, out=tmp_path / "r", names=["a", "a"]))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_report(ReportConfig(runs=[tmp_path / "nowhere"], out=tmp_path / "r"))
    unfinished = tmp_path / "unfinished"  # a run killed before it wrote results.json
    shutil.copytree(runs["expert"], unfinished)
    (unfinished / "results.json").unlink()
    with pytest.raises(
        FileNotFoundError, match="unfinished has no results.json.*finish `vlar eval`"
    ):
        write_report(ReportConfig(runs=[runs["expert"], unfinished], out=tmp_path / "r"))
    assert not (tmp_path / "r").exists()  # nothing written on a refused report
    assert main(["report", str(unfinished), "--out", str(tmp_path / "r")]) == 2


def test_overwrite_protection(runs, tmp_path, capsys):
    out = tmp_path / "report"
    three = [str(runs[f"drift-{d}"]) for d in DRIFTS]
    assert main(["report", *three, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out}/report.md" in printed and "overall" in printed
    assert (out / "sweep_policy_args.position_drift.png").is_file()
    with pytest.raises(FileExistsError, match="previous report; pass --overwrite"):
        write_report(ReportConfig(runs=[runs["expert"]], out=out))
    assert main(["report", str(runs["expert"]), "--out", str(out)]) == 2
    # --overwrite replaces it whole: the old sweep plots go
    args = ["report", three[0], str(runs["expert"]), "--out", str(out), "--overwrite"]
    assert main(args) == 0
    assert not list(out.glob("sweep_*.png"))
    assert json.loads((out / "report_config.json").read_text())["runs"] == args[1:3]
    # a folder that is not a report is never written into
    with pytest.raises(FileExistsError, match="not a report of `vlar report`"):
        write_report(ReportConfig(runs=[runs["expert"]], out=runs["expert"], overwrite=True))
    # (the run's own lock file, .lock, stays beside them)
    assert sorted(p.name for p in runs["expert"].iterdir() if p.name != ".lock") == [
        "config.json",
        "eval.mcap",
        "results.json",
    ]
