"""The learning-benchmark harness: IQM and stratified bootstrap, the report, the resumable grid."""

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.bench import grid as grid_module
from agent.bench.grid import Grid, Job, parse_label, run_local
from agent.bench.report import Curve, _figure, build, load
from agent.bench.stats import iqm, mean_ranks, stratified_bootstrap_ci
from agent.cli import main
from agent.train import METRIC_FIELDS

# A run of the toy task short enough for a test: two query rounds, two evaluations.
TOY_OPTIONS = (
    "--seed-env-steps 100 --eval-every-env-steps 200 --first-round-env-step 100 --no-compile"
)


def _toy_grid(methods=("ubp2", "mbp"), env_steps=300, more_options="") -> Grid:
    return Grid(
        tasks=["toy-reach"],
        methods=list(methods),
        seeds=[0],
        env_steps=env_steps,
        budget=10,
        queries_per_round=10,
        round_every_env_steps=100,
        train_options=TOY_OPTIONS + more_options,
    )


# --- statistics -----------------------------------------------------------------------------
def test_iqm_is_the_mean_of_the_middle_half():
    # 8 values: drop 2 at each end, average 3, 4, 5, 6.
    assert iqm(np.arange(1.0, 9.0).reshape(8, 1)) == pytest.approx(4.5)
    assert iqm(np.array([[1.0, 8.0], [2.0, 7.0], [3.0, 6.0], [4.0, 5.0]])) == pytest.approx(4.5)
    # 3 values: ⌊3/4⌋ = 0 dropped, so the plain mean; an outlier among 4 values is dropped.
    assert iqm(np.array([[0.0], [1.0], [1.0]])) == pytest.approx(2 / 3)
    assert iqm(np.array([[0.0], [10.0], [1.0], [2.0]])) == pytest.approx(1.5)
    # per step along a third axis
    curves = np.stack([np.arange(1.0, 9.0), 10 * np.arange(1.0, 9.0)], axis=-1)[:, None, :]
    np.testing.assert_allclose(iqm(curves), [4.5, 45.0])


def test_bootstrap_is_stratified_by_task():
    # Task A always 0, task B always 1: a bootstrap within each task always draws four 0s and
    # four 1s, whose IQM is 0.5. A bootstrap over the pooled runs would not.
    scores = np.array([[0.0, 1.0]] * 4)
    lower, upper = stratified_bootstrap_ci(scores, reps=500)
    assert lower == pytest.approx(0.5) and upper == pytest.approx(0.5)


def test_bootstrap_interval_by_hand():
    # One task, runs {0, 1}: resampled means are 0, 0.5, 1 with probability 1/4, 1/2, 1/4, so
    # the 2.5 and 97.5 percentiles are 0 and 1; identical runs give a zero-width interval.
    lower, upper = stratified_bootstrap_ci(np.array([[0.0], [1.0]]), reps=4000)
    assert (float(lower), float(upper)) == (0.0, 1.0)
    lower, upper = stratified_bootstrap_ci(np.full((3, 2, 4), 0.7), reps=200)
    np.testing.assert_allclose(lower, 0.7)
    np.testing.assert_allclose(upper, 0.7)


def test_interval_narrows_with_more_runs_and_holds_the_estimate():
    rng = np.random.default_rng(0)
    few, many = rng.uniform(size=(4, 1)), rng.uniform(size=(64, 1))
    lo_few, hi_few = stratified_bootstrap_ci(few)
    lo_many, hi_many = stratified_bootstrap_ci(many)
    assert hi_many - lo_many < hi_few - lo_few
    assert lo_many <= iqm(many) <= hi_many


def test_mean_ranks_average_ties():
    table = {"a": {"x": 1.0, "y": 0.5, "z": 0.5}, "b": {"x": 0.2, "y": 0.9}}
    # task a: x 1, y and z share 2.5; task b: y 1, x 2.
    assert mean_ranks(table) == {"x": 1.5, "y": 1.75, "z": 2.5}


# --- report ---------------------------------------------------------------------------------
def _fake_run(
    root: Path,
    task: str,
    method: str,
    seed: int,
    successes: list[float],
    finished: bool = True,
    planned: tuple[int, ...] = (),
    timed: dict[str, float] | None = None,
) -> None:
    """`timed`: seconds per evaluation row in each timing column (0 in the other rows); without
    it the timing columns are empty, as in runs from before they existed."""
    folder = root / task / method / f"seed{seed}"
    idle = dict.fromkeys(timed, 0.0) if timed else {}
    folder.mkdir(parents=True)
    with (folder / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, METRIC_FIELDS)
        writer.writeheader()
        for won in planned:  # training episodes while planning
            writer.writerow({"env_step": 5_000, "phase": "plan", "episode_success": won, **idle})
        writer.writerow({"env_step": 6_000, "phase": "policy", "episode_success": 1, **idle})
        for i, success in enumerate(successes, start=1):
            writer.writerow(
                {
                    "env_step": i * 10_000,
                    "eval_success": success,
                    "reward_accuracy": round(0.9 - 0.01 * i, 2),
                    "wall_s": i * 360.0,
                    **(timed or {}),
                }
            )
    if finished:
        summary = {"env_steps": len(successes) * 10_000, "budget_switch_env_step": 40_000}
        (folder / "summary.json").write_text(json.dumps(summary))


def test_runs_that_won_the_same_episodes_tie_though_written_to_3_decimals(tmp_path):
    results = tmp_path / "results"
    # 3 evaluation episodes: the trainer writes 1/3 as 0.333 and 2/3 as 0.667
    for method, seeds in (("ubp2", (1.0, 0.333)), ("mrn", (0.667, 0.667))):
        for seed, last in enumerate(seeds):
            _fake_run(results, "window-close-v3", method, seed, [0.0, last])
            config = results / "window-close-v3" / method / f"seed{seed}" / "config.json"
            config.write_text(json.dumps({"run": {"eval_episodes": 3}}))
    text = build(results, None, reps=300)
    assert "mrn is above" not in text
    assert "| ubp2 | oracle | 1.50 | 1 |" in text and "| mrn | oracle | 1.50 | 1 |" in text
    # without the episode count the written figures are all there is: 0.667 is above 0.6665
    for config in results.glob("*/*/seed*/config.json"):
        config.unlink()
    text = build(results, None, reps=300)
    assert "window-close-v3: mrn is above UBP2 at 20,000 env steps" in text


def test_report_tables_ranks_and_where_ubp2_lost(tmp_path):
    results = tmp_path / "results"
    for seed, values in enumerate(([0, 1.0], [0, 1.0], [0, 0.0])):
        _fake_run(results, "door-close-v3", "ubp2", seed, [0.0] * 8 + values, planned=(1, 0, 0, 0))
        _fake_run(results, "door-close-v3", "mbp", seed, [0.0] * 10)
        _fake_run(results, "window-close-v3", "ubp2", seed, [0.0] * 10)
        _fake_run(results, "window-close-v3", "mbp", seed, [1.0] * 10)
    # a fourth seed still running stays out of the curves (it would cut them at 30k)
    _fake_run(results, "door-close-v3", "ubp2", 3, [0.0, 0.5, 1.0], finished=False)
    _fake_run(results, "door-close-v3", "mbp", 3, [], finished=False)  # just started
    plot = tmp_path / "img" / "learning.png"
    text = build(results, plot, reps=300)
    lines = text.splitlines()
    row = next(line for line in lines if line.startswith("| door-close-v3 | ubp2 |"))
    # 3 seeds at 100k: 1, 1, 0 -> IQM (= mean for 3) 0.67; wall 360 s per 10k = 0.10 h.
    assert "| 0.67 [0.00, 1.00] |" in row and row.endswith("| 0.10 |")
    assert "| 3 | 100,000 |" in row and "| 40,000 |" in row
    # accuracy 0.9 - 0.01 i at 10k i: 0.86 at the switch (40k), 0.80 at the end (100k)
    assert "| 0.860 | 0.800 | 40,000 |" in row
    # two of three seeds reached 0.8; a quarter of the planning-phase episodes succeeded
    # (the policy-phase episode does not count)
    assert "| 2/3 | 0.25 |" in row
    mbp = next(line for line in lines if line.startswith("| door-close-v3 | mbp |"))
    assert "| 0/3 | – |" in mbp
    # mean rank: ubp2 1st on door-close, 2nd on window-close -> 1.5 each
    assert "| ubp2 | oracle | 1.50 | 2 |" in lines and "| mbp | oracle | 1.50 | 2 |" in lines
    # across tasks at 100k: ubp2 values (1, 1, 0, 0, 0, 0) -> IQM of the middle 4 = 0.25
    overall = next(line for line in lines if line.startswith("| ubp2 | 3×2 "))
    assert overall.split("|")[-2].strip().startswith("0.25")
    assert any("window-close-v3: mbp is above UBP2 at 100,000" in line for line in lines)
    assert not any("every method has finished all its seeds" in line for line in lines)
    assert plot.exists() and plot.stat().st_size > 10_000
    assert lines[-4] == "| door-close-v3 | ubp2 | 3 | 30,000 | 10k: 0.00, 20k: 0.50, 30k: 1.00 |"
    assert lines[-3] == "| door-close-v3 | mbp | 3 | 6,000 | none yet |"


def test_report_shows_where_the_wall_time_went_in_the_runs_that_time_it(tmp_path):
    from agent.bench.report import TIME_COLUMNS
    from agent.train import TIMED_PARTS

    assert list(TIME_COLUMNS) == [f"{part}_s" for part in TIMED_PARTS]
    assert set(TIME_COLUMNS) <= set(METRIC_FIELDS)
    results = tmp_path / "results"
    _fake_run(results, "door-close-v3", "ubp2", 0, [0.0] * 10)  # from before the columns
    title = "Where the wall time went, in the runs that time it"
    assert not any(line.startswith(title) for line in build(results, None, reps=50).splitlines())
    timed = {"select_s": 36.0, "reward_fit_s": 72.0, "eval_s": 18.0, "checkpoint_s": 3.6}
    for seed in (1, 2):
        _fake_run(results, "door-close-v3", "ubp2", seed, [0.0] * 10, timed=timed)
    _fake_run(results, "door-close-v3", "pebble", 0, [0.0] * 10, timed={**timed, "eval_s": 0.0})
    lines = build(results, None, reps=50).splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(title))
    assert lines[start + 2] == (
        "| task | method | seeds | query selection | reward fits | evaluation | checkpoints "
        "| the rest |"
    )
    # 10 evaluation rows in 3,600 s: 360 s of selection is 10%, and so on
    assert lines[start + 4 : start + 6] == [
        "| door-close-v3 | ubp2 | 2 | 10% | 20% | 5% | 1% | 64% |",
        "| door-close-v3 | pebble | 1 | 10% | 20% | 0% | 1% | 69% |",
    ]


def test_report_says_which_cpu_each_runs_wall_clock_was_measured_on(tmp_path):
    results = tmp_path / "results"
    _fake_run(results, "door-close-v3", "ubp2", 0, [0.0] * 10)  # from before the record
    title = "The CPUs the wall clocks were measured on"
    assert not any(line.startswith(title) for line in build(results, None, reps=50).splitlines())

    def ran_on(label, seed, *parts):
        _fake_run(results, "door-close-v3", label, seed, [0.0] * 10)
        summary = results / "door-close-v3" / label / f"seed{seed}" / "summary.json"
        machines = [
            {"from_env_step": step, "cpu": cpu, "cores": 2, "native_bf16": cpu == "Xeon"}
            for step, cpu in parts
        ]
        summary.write_text(json.dumps({**json.loads(summary.read_text()), "machines": machines}))

    ran_on("mrn", 0, (0, "AMD EPYC"))
    ran_on("mrn", 1, (0, "AMD EPYC"), (40_000, "AMD EPYC"))  # resumed on the same kind
    ran_on("rune", 0, (0, "Xeon"), (50_000, "AMD EPYC"))
    ran_on("pebble", 0, (30_000, "AMD EPYC"))  # started before the record existed
    line = next(x for x in build(results, None, reps=50).splitlines() if x.startswith(title))
    assert line.endswith(
        "AMD EPYC: door-close-v3 mrn ×2; Xeon with bf16 units then AMD EPYC: door-close-v3 "
        "rune ×1; not recorded: 1 run; not recorded then AMD EPYC: door-close-v3 pebble ×1."
    )
    # the same model name with and without bf16 units is two CPUs
    summary = results / "door-close-v3" / "mrn" / "seed1" / "summary.json"
    record = json.loads(summary.read_text())
    record["machines"][1]["native_bf16"] = True
    summary.write_text(json.dumps(record))
    line = next(x for x in build(results, None, reps=50).splitlines() if x.startswith(title))
    assert "AMD EPYC: door-close-v3 mrn ×1; AMD EPYC then AMD EPYC with bf16 units: " in line
    # a model-based run in the precision its CPU does not default to says so (the model-free
    # baselines have no precision to choose: mrn's config is not read for it)
    config = summary.parent / "config.json"
    config.write_text(json.dumps({"model": {"bf16": False}}))
    for seed, cpu, bf16 in ((1, "AMD EPYC", False), (2, "AMD EPYC", True), (3, "Xeon", False)):
        ran_on("ubp2", seed, (0, cpu))
        (results / "door-close-v3" / "ubp2" / f"seed{seed}" / "config.json").write_text(
            json.dumps({"model": {"bf16": bf16}})
        )
    line = next(x for x in build(results, None, reps=50).splitlines() if x.startswith(title))
    assert "AMD EPYC then AMD EPYC with bf16 units: door-close-v3 mrn ×1;" in line
    assert "AMD EPYC: door-close-v3 mrn ×1, door-close-v3 ubp2 ×1;" in line
    assert "AMD EPYC, in bf16: door-close-v3 ubp2 ×1;" in line
    assert "Xeon with bf16 units, in fp32: door-close-v3 ubp2 ×1;" in line
    config.unlink()
    for seed in (1, 2, 3):
        shutil.rmtree(results / "door-close-v3" / "ubp2" / f"seed{seed}")
    record["machines"][1]["native_bf16"] = False
    summary.write_text(json.dumps(record))
    # one CPU for every run: said once
    for label in ("pebble", "rune", "ubp2"):
        shutil.rmtree(results / "door-close-v3" / label)
    assert "\nEvery run ran on AMD EPYC.\n" in build(results, None, reps=50)


def test_an_incomplete_task_keeps_the_comparison_on_the_finished_ones(tmp_path):
    results = tmp_path / "results"
    for seed in range(3):
        for task in ("door-close-v3", "window-close-v3"):
            _fake_run(results, task, "ubp2", seed, [1.0] * 10)
            _fake_run(results, task, "mbp", seed, [0.0] * 9 + [seed / 2])
    _fake_run(results, "door-open-v3", "ubp2", 0, [0.0] * 10)  # the new task's first run
    _fake_run(results, "door-close-v3", "mbp@mistake", 0, [1.0] * 10)  # a teacher variant
    lines = build(results, None, reps=300).splitlines()
    # the variant is compared with UBP2 under its own teacher only, and there is none yet
    assert not any("mbp@mistake" in line for line in lines if "above" in line)
    assert "| mbp@mistake |" not in "\n".join(
        lines[lines.index("| method | teacher | mean rank | tasks |") :]
    )
    _fake_run(results, "door-close-v3", "ubp2@mistake", 0, [0.0] * 10)
    lines = build(results, None, reps=300).splitlines()
    assert "- door-close-v3: mbp@mistake is above UBP2@mistake at 100,000 env steps " in "\n".join(
        lines
    )
    ranks = lines[lines.index("| method | teacher | mean rank | tasks |") + 2 :]
    # the oracle's ranks first, then the noisy teacher's, each ranked within its teacher
    assert ranks[:4] == [
        "| ubp2 | oracle | 1.00 | 2 |",
        "| mbp | oracle | 2.00 | 2 |",
        "| mbp@mistake | mistake | 1.00 | 1 |",
        "| ubp2@mistake | mistake | 2.00 | 1 |",
    ]
    first = lines.index(
        "All 3 tasks together (IQM over seeds × tasks, bootstrap stratified by task; a method "
        "counts as many seeds on every task as it finished on its least-run one, the lowest "
        "seeds: the runs column):"
    )
    title = (
        "The 2 tasks on which every method has finished all its seeds "
        "(door-close-v3, window-close-v3), together:"
    )
    second = lines.index(title)
    # over all three tasks only ubp2 ran everywhere, and only with seed 0: 1, 1, 0
    assert [line.split("|")[1:3] for line in lines[first + 4 : second - 1]] == [[" ubp2 ", " 1×3 "]]
    assert lines[first + 4].split("|")[-2].strip().startswith("0.67")
    rows = {line.split("|")[1].strip(): line for line in lines[second + 4 : second + 6]}
    assert set(rows) == {"ubp2", "mbp"}
    assert rows["ubp2"].startswith("| ubp2 | 3×2 ") and "| 1.00 [1.00, 1.00] |" in rows["ubp2"]
    # mbp at 100k: 0, 0.5, 1 on both tasks -> IQM of the middle four of six = 0.5
    assert rows["mbp"].startswith("| mbp | 3×2 ")
    assert rows["mbp"].split("|")[-2].strip().startswith("0.50")


def test_a_ubp2_preset_is_compared_with_the_baselines_and_ranked_once_it_ran_everywhere(
    tmp_path,
):
    results = tmp_path / "results"
    for seed in range(3):
        for task in ("door-close-v3", "window-close-v3"):
            _fake_run(results, task, "ubp2", seed, [0.0] * 10)
            _fake_run(results, task, "pebble", seed, [0.0] * 9 + [0.5])
    for seed in range(3):  # the presets have run on door-close only, so far
        _fake_run(results, "door-close-v3", "ubp2-novelty", seed, [0.0] * 9 + [seed / 4])
        _fake_run(results, "door-close-v3", "horizon-5", seed, [0.0] * 10)  # an ablation
    lines = build(results, None, reps=300).splitlines()
    lost = [line for line in lines if " is above " in line]
    # the presets are measured against the baseline, never reported as beating UBP2
    assert lost == [
        "- door-close-v3: pebble is above UBP2 at 100,000 env steps (0.50 against 0.00).",
        "- door-close-v3: pebble is above horizon-5 at 100,000 env steps (0.50 against 0.00).",
        "- door-close-v3: pebble is above ubp2-novelty at 100,000 env steps (0.50 against 0.25).",
        "- window-close-v3: pebble is above UBP2 at 100,000 env steps (0.50 against 0.00).",
    ]
    ranks = lines[lines.index("| method | teacher | mean rank | tasks |") + 2 :]
    # ranked on door-close alone, the preset (0.25) would push ubp2 to 3rd there
    assert ranks[:3] == ["| pebble | oracle | 1.00 | 2 |", "| ubp2 | oracle | 2.00 | 2 |", ""]
    assert ranks[3] == (
        "Not ranked until they have finished runs on every task of their teacher: "
        "horizon-5 (1 of 2 tasks), ubp2-novelty (1 of 2 tasks)."
    )
    # UBP2 first, then its presets, then the baselines
    table = [line.split("|")[2].strip() for line in lines if line.startswith("| door-close-v3 |")]
    assert table[:4] == ["ubp2", "horizon-5", "ubp2-novelty", "pebble"]
    for seed in range(3):
        _fake_run(results, "window-close-v3", "ubp2-novelty", seed, [0.0] * 9 + [1.0])
    lines = build(results, None, reps=300).splitlines()
    ranks = lines[lines.index("| method | teacher | mean rank | tasks |") + 2 :]
    # door-close: pebble 1, preset 2, ubp2 3; window-close: preset 1, pebble 2, ubp2 3
    # (a tie is listed in the tables' order)
    assert ranks[:3] == [
        "| ubp2-novelty | oracle | 1.50 | 2 |",
        "| pebble | oracle | 1.50 | 2 |",
        "| ubp2 | oracle | 3.00 | 2 |",
    ]
    assert ranks[4] == (
        "Not ranked until they have finished runs on every task of their teacher: "
        "horizon-5 (1 of 2 tasks)."
    )


def test_a_method_keeps_its_colour_in_every_panel():
    def curve(value):
        return Curve([10_000, 20_000], np.full(2, value), np.zeros(2), np.ones(2), 3)

    per_task = {
        "door-close-v3": {
            "ubp2": curve(0.5),
            "mbp": curve(0.4),
            "pebble": curve(0.9),
            "ubp2@mistake": curve(0.2),  # a noisy-teacher run: ubp2's colour, dashed
        },
        "window-close-v3": {"ubp2": curve(0.6), "pebble": curve(0.3)},  # no mbp here
    }
    overall = {"ubp2": curve(0.55), "mbp": None, "pebble": curve(0.6)}
    finished = {"ubp2": curve(0.7), "mbp": curve(0.2), "pebble": curve(0.6)}
    fig = _figure(per_task, overall, finished)
    assert [ax.get_title() for ax in fig.axes] == [
        "all tasks",
        "tasks every method finished",
        *per_task,
    ]
    colours = [
        {line.get_label().split()[0]: line.get_color() for line in ax.get_lines()}
        for ax in fig.axes
    ]
    both = ["pebble", "ubp2"]
    assert [sorted(c) for c in colours] == [
        both,
        ["mbp", *both],
        ["mbp", *both, "ubp2@mistake"],
        both,
    ]
    for method in ("ubp2", "mbp", "pebble"):
        assert len({c[method] for c in colours if method in c}) == 1, (method, colours)
    assert len(set(colours[2].values())) == 3  # the methods are told apart
    styles = {line.get_label().split()[0]: line.get_linestyle() for line in fig.axes[2].get_lines()}
    assert colours[2]["ubp2@mistake"] == colours[2]["ubp2"]
    assert styles["ubp2@mistake"] == "--" and styles["ubp2"] == "-"


def test_a_panel_of_many_presets_tells_them_apart_with_its_legend_below_the_curves():
    labels = [
        "ubp2", "ubp2-plain", "mbp", "mbp-plain", "pebble", "rune", "mrn", "ubp2-top",
        "ubp2-top-fit10", "ubp2-top-refit", "ubp2-novelty", "ubp2-pretrain", "horizon-5",
    ]  # fmt: skip
    curve = Curve([10_000, 20_000], np.full(2, 0.5), np.zeros(2), np.ones(2), 3)
    fig = _figure({"door-close-v3": dict.fromkeys(labels, curve)}, {})
    ax = fig.axes[0]
    assert len({line.get_color() for line in ax.get_lines()}) == len(labels)
    fig.canvas.draw()
    legend, panel = ax.get_legend().get_window_extent(), ax.get_window_extent()
    assert legend.y1 < panel.y0  # under the panel, not over its curves or its title


def test_report_cli_writes_its_docs_section(tmp_path):
    results = tmp_path / "results"
    _fake_run(results, "door-close-v3", "ubp2", 0, [0.0, 1.0])
    doc = tmp_path / "benchmarks.md"
    doc.write_text("# Benchmarks\n\n<!-- learning:begin -->\nold\n<!-- learning:end -->\ntail\n")
    code = main(
        [
            "bench",
            "report",
            "--results",
            str(results),
            "--plot",
            str(tmp_path / "l.png"),
            "--write-docs",
            str(doc),
        ]
    )
    text = doc.read_text()
    assert code == 0 and "old" not in text and "| door-close-v3 | ubp2 | 1 |" in text
    # re-evaluations are looked for beside --results, not in this repository's folder
    assert "Re-evaluated" not in text
    assert text.endswith("<!-- learning:end -->\ntail\n")
    assert "](l.png)" in text and (tmp_path / "l.png").exists()
    assert main(["bench", "report", "--results", str(tmp_path / "none")]) == 2


def test_report_cli_draws_its_plot_beside_the_file_it_writes_or_beside_the_results(
    tmp_path, capsys, monkeypatch
):
    results = tmp_path / "runs" / "learning"
    _fake_run(results, "door-close-v3", "ubp2", 0, [0.0, 1.0])
    monkeypatch.chdir(tmp_path)  # a plot under ./docs/img would be this repository's
    assert main(["bench", "report", "--results", str(results), "--reps", "50"]) == 0
    plot = tmp_path / "runs" / "learning.png"
    assert plot.stat().st_size > 10_000 and f"]({plot.as_posix()})" in capsys.readouterr().out
    assert not (tmp_path / "docs").exists()
    doc = tmp_path / "site" / "benchmarks.md"
    doc.parent.mkdir()
    doc.write_text("<!-- learning:begin -->\n<!-- learning:end -->\n")
    args = ["bench", "report", "--results", str(results), "--reps", "50", "--write-docs", str(doc)]
    assert main(args) == 0
    assert (doc.parent / "img" / "learning.png").exists()
    assert "](img/learning.png)" in doc.read_text()


# --- the grid -------------------------------------------------------------------------------
def test_job_folders_commands_and_task_budgets(tmp_path):
    job = Job("door-close-v3", "pebble", 2, 100_000, teacher="mistake")
    assert job.folder(tmp_path) == tmp_path / "door-close-v3" / "pebble@mistake" / "seed2"
    args = job.train_args(tmp_path / "x", threads=1)
    assert args[args.index("--budget") + 1] == "500" and "--resume" in args
    assert args[args.index("--teacher") + 1] == "mistake"
    assert parse_label(job.label) == ("pebble", "mistake")
    oracle = Job("door-close-v3", "pebble", 2, 100_000)
    assert oracle.label == "pebble" and parse_label(oracle.label) == ("pebble", "oracle")
    drawer = Job("drawer-open-v3", "ubp2", 0, 100_000, budget=1000).train_args(tmp_path, 1)
    assert drawer[drawer.index("--budget") + 1] == "1000"
    assert drawer[drawer.index("--queries-per-round") + 1] == "100"


def test_grid_runs_what_is_missing_and_resumes_without_redoing(tmp_path):
    results = tmp_path / "results"
    grid = _toy_grid(methods=("ubp2", "mbp"))
    # mbp was finished by an earlier grid: it must not run again.
    done = grid.jobs[1].folder(results)
    done.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps({"env_steps": 300}))
    # a summary of a shorter run does not count as finished
    assert [j.method for j in grid.pending(results)] == ["ubp2"]
    assert [j.method for j in _toy_grid(env_steps=400).pending(results)] == ["ubp2", "mbp"]

    events: list[tuple[str, str]] = []
    status = run_local(
        grid.pending(results), results, 2, 1, report=lambda e, j: events.append((e, j.method))
    )
    assert status == {grid.jobs[0]: 0} and events == [("start", "ubp2"), ("done", "ubp2")]
    ubp2 = grid.jobs[0].folder(results)
    rows = list(csv.DictReader((ubp2 / "metrics.csv").open()))
    assert int(rows[-1]["env_step"]) == 300 and rows[-1]["eval_success"] != ""
    assert grid.pending(results) == []
    stamp = (ubp2 / "metrics.csv").stat().st_mtime_ns
    assert main(["bench", "learning", "--tasks", "toy-reach", "--methods", "ubp2", "mbp",
                 "--seeds", "0", "--env-steps", "300", "--results", str(results)]) == 0  # fmt: skip
    assert (ubp2 / "metrics.csv").stat().st_mtime_ns == stamp


def test_grid_leaves_a_run_another_process_is_writing_to_it(tmp_path, hold_run_folder, capsys):
    results = tmp_path / "results"
    grid = _toy_grid(methods=("ubp2", "mbp"))
    hold_run_folder(grid.jobs[0].folder(results))  # ubp2: a second grid over the same results
    argv = ["bench", "learning", "--tasks", "toy-reach", "--methods", "ubp2", "mbp",
            "--seeds", "0", "--env-steps", "300", "--results", str(results)]  # fmt: skip
    assert main([*argv, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "0 of 2 runs finished; 1 to go" in out
    assert "running in another process, skipped: toy-reach ubp2 seed 0" in out
    assert "  toy-reach mbp seed 0" in out and "  toy-reach ubp2 seed 0" not in out


def test_grid_looks_again_before_each_run_so_two_grids_share_one_list(
    tmp_path, hold_run_folder, monkeypatch
):
    """Two grids over one results folder make their lists when they start; by the time one
    reaches a run, the other may have finished it or be writing it."""
    results = tmp_path / "results"
    jobs = _toy_grid(methods=("ubp2", "mbp", "pebble")).pending(results)  # a list made now
    ubp2, mbp = jobs[0].folder(results), jobs[1].folder(results)
    ubp2.mkdir(parents=True)
    (ubp2 / "summary.json").write_text(json.dumps({"env_steps": 300}))  # finished since
    hold_run_folder(mbp)  # and being written since
    events: list[tuple[str, str]] = []
    status = run_local(jobs, results, 1, 1, report=lambda e, j: events.append((e, j.method)))
    assert events == [
        ("finished by another process, skipped", "ubp2"),
        ("running in another process, skipped", "mbp"),
        ("start", "pebble"),
        ("done", "pebble"),
    ]
    assert status == {jobs[2]: 0}
    assert not (ubp2 / "metrics.csv").exists() and not (mbp / "metrics.csv").exists()
    # A trainer that finds its folder taken as it starts (the other grid started the run in
    # the same moment, after this one looked) is told apart from a failed run.
    rune = _toy_grid(methods=("rune",)).jobs[0]
    hold_run_folder(rune.folder(results))
    looks = [False]  # the look before the start misses the other process; later ones see it
    real = grid_module.in_use
    monkeypatch.setattr(grid_module, "in_use", lambda f: looks.pop() if looks else real(f))
    events.clear()
    assert run_local([rune], results, 1, 1, report=lambda e, j: events.append((e, j.method))) == {}
    assert events == [("start", "rune"), ("running in another process, skipped", "rune")]
    assert "in use by another run" in (rune.folder(results) / "train.log").read_text()


def test_a_ray_task_leaves_a_run_another_process_is_writing_on_its_node(
    tmp_path, hold_run_folder, monkeypatch
):
    """The Ray task looks at the worker's folder itself (the driver only sees its own
    results): a run being written there is left to its writer, and none of its unfinished
    files come back to overwrite the driver's copy."""
    job = _toy_grid(methods=("mbp",)).jobs[0]
    folder = job.folder(tmp_path / "worker")
    hold_run_folder(folder)
    (folder / "metrics.csv").write_text("env_step\n500\n")  # the other process's, unfinished
    args = job.train_args(folder, 1)
    assert grid_module._ray_train(args, str(folder)) == {"returncode": 0, "in_use": 1}
    assert not (folder / "train.log").exists()  # nothing was started
    # the look before the start misses the other process (it took the folder in the same
    # moment): the trainer refuses the folder, and still nothing comes back
    looks = [False]
    real = grid_module.in_use
    monkeypatch.setattr(grid_module, "in_use", lambda f: looks.pop() if looks else real(f))
    files = grid_module._ray_train(args, str(folder))
    assert files["in_use"] == 1 and files["returncode"] != 0 and "metrics.csv" not in files
    assert "in use by another run" in (folder / "train.log").read_text()


def test_a_run_stopped_on_request_ends_the_grid_and_is_not_called_a_failure(
    tmp_path, monkeypatch, capsys
):
    """Ctrl-C or SIGTERM sent to one trainer alone (it exits STOPPED, with a checkpoint; the
    trainer's side is test_cli's SIGTERM test): the grid starts no further run."""
    results = tmp_path / "results"
    grid = _toy_grid(methods=("ubp2", "mbp"))
    real = grid_module.train_command

    def first_one_stopped(job, out, threads):
        if job.method == "ubp2":
            return [sys.executable, "-c", f"raise SystemExit({grid_module.STOPPED})"]
        return real(job, out, threads)

    monkeypatch.setattr(grid_module, "train_command", first_one_stopped)
    events: list[tuple[str, str]] = []
    status = run_local(
        grid.pending(results), results, 1, 1, report=lambda e, j: events.append((e, j.method))
    )
    assert status == {grid.jobs[0]: grid_module.STOPPED}
    assert events == [("start", "ubp2"), ("stopped", "ubp2")]
    assert not grid.jobs[1].folder(results).exists()  # mbp never started
    argv = ["bench", "learning", "--tasks", "toy-reach", "--methods", "ubp2", "mbp", "--seeds",
            "0", "--env-steps", "300", "--results", str(results), "--parallel", "1"]  # fmt: skip
    capsys.readouterr()
    assert main(argv) == grid_module.STOPPED
    out = capsys.readouterr().out
    assert "stopped: toy-reach ubp2 seed 0" in out and "failed" not in out
    assert "the same command resumes the runs not finished" in out
    assert "start: toy-reach mbp" not in out


def _run_folder(
    folder: Path,
    rows: list[tuple[int, float, str, str]],
    target: int,
    done=False,
    checkpoint=True,
    **config,
):
    """A run folder as the trainer leaves it: rows of (env step, wall s, phase, eval), and a
    checkpoint unless `checkpoint` is false (committed metrics in a fresh checkout)."""
    folder.mkdir(parents=True)
    if checkpoint:
        (folder / "checkpoint").mkdir()
        (folder / "checkpoint" / "trainer.json").write_text("{}")
    with (folder / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, METRIC_FIELDS, restval="")
        writer.writeheader()
        for step, wall, phase, success in rows:
            writer.writerow(
                dict(env_step=step, wall_s=wall, phase=phase, eval_success=success, labels_used=7)
            )
    run = {"env_steps": target, **config.pop("run", {})}
    (folder / "config.json").write_text(json.dumps({"run": run, **config}))
    if done:
        (folder / "summary.json").write_text(json.dumps({"env_steps": target}))


def test_status_tells_finished_running_and_stopped_runs_and_the_time_to_go(
    tmp_path, hold_run_folder, capsys
):
    results = tmp_path / "results"
    pace = [(10_000, 3600.0, "plan", "0.333"), (12_500, 4500.0, "plan", ""),
            (15_000, 5400.0, "plan", "")]  # fmt: skip
    _run_folder(results / "door-close-v3" / "ubp2" / "seed0", pace, 100_000)
    _run_folder(results / "door-close-v3" / "ubp2" / "seed1", pace, 100_000)
    hold_run_folder(results / "door-close-v3" / "ubp2" / "seed1")
    # the same metrics without a checkpoint (a fresh checkout): resuming starts it from 0
    _run_folder(results / "door-close-v3" / "ubp2" / "seed2", pace, 100_000, checkpoint=False)
    end = [(100_000, 7200.0, "policy", "1.000")]
    _run_folder(results / "door-close-v3" / "pebble@mistake" / "seed2", end, 100_000, done=True)
    short = [(50_000, 1800.0, "policy", "0.500")]  # a summary of a shorter run: not finished
    _run_folder(results / "window-close-v3" / "mbp" / "seed0", short, 100_000, checkpoint=False)

    assert main(["bench", "status", "--results", str(results)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {tuple(line.split()[:3]): line.split() for line in lines[1:-1]}
    # 5,000 env steps in 1,800 s: 1.00 h per 10k, and 85,000 steps to go take 8.5 h
    # (no finished run of door-close UBP2 to take a pace after the switch from)
    stopped = rows["door-close-v3", "ubp2", "0"]  # wall 1.50 h, 1.00 h per 10k, 8.5 h to go
    assert stopped[3:5] == ["stopped", "15,000"]
    assert stopped[-5:] == ["1.50", "1.00", "-", "8.5", "h"]
    assert rows["door-close-v3", "ubp2", "1"][3] == "running"
    assert stopped[7:11] == ["plan", "7", "10k:", "0.33"]  # phase, labels, last evaluation
    finished = rows["door-close-v3", "pebble@mistake", "2"]
    assert finished[3] == "finished" and finished[-1] == "-"
    restarts = rows["door-close-v3", "ubp2", "2"]  # all 100,000 steps to go at 1.00 h per 10k
    assert restarts[3:5] == ["restarts", "15,000"] and restarts[-2:] == ["10.0", "h"]
    assert rows["window-close-v3", "mbp", "0"][3] == "restarts"
    assert lines[-1] == (
        "1 finished, 1 running, 1 stopped, "
        "2 without a checkpoint (the grid command starts them again at 0)"
    )
    assert main(["bench", "status", "--results", str(tmp_path / "none")]) == 0
    assert "no runs under" in capsys.readouterr().out


SWITCH_AT_49K = dict(
    run={"seed_env_steps": 4_000},
    query={"budget": 500, "queries_per_round": 50, "first_round_env_step": 4_000,
           "round_every_env_steps": 5_000},
)  # fmt: skip
"""Budget 500 in rounds of 50 every 5,000 env steps from 4,000: the last round is at 49,000."""


def test_status_counts_the_steps_after_the_switch_at_the_pace_finished_runs_kept(tmp_path, capsys):
    results = tmp_path / "results"
    settings = SWITCH_AT_49K
    # planning at 1.00 h per 10k env steps
    asking = [(10_000, 3600.0, "plan", "0.333"), (15_000, 5400.0, "plan", "")]
    _run_folder(results / "door-close-v3" / "ubp2" / "seed1", asking, 100_000, **settings)
    # finished runs of the same task and method, any teacher: 0.10 and 0.30 h per 10k after
    # their switch (median 0.20); a window-close run and an MBP run do not count
    for label, hours in (("ubp2", 0.1), ("ubp2@mistake", 0.3), ("mbp", 5.0)):
        end = 9000.0 + 5 * 3600 * hours
        after = [(50_000, 9000.0, "policy", ""), (100_000, end, "policy", "1.0")]
        _run_folder(results / "door-close-v3" / label / "seed0", after, 100_000, done=True)
    slow = [(50_000, 9000.0, "policy", ""), (100_000, 99_000.0, "policy", "1.0")]
    _run_folder(results / "window-close-v3" / "ubp2" / "seed0", slow, 100_000, done=True)
    # past its switch a run goes at its own recent pace
    acting = [(55_000, 7200.0, "policy", "1.0"), (60_000, 7380.0, "policy", "")]
    _run_folder(results / "door-close-v3" / "ubp2" / "seed2", acting, 100_000, **settings)
    # a preset of UBP2 that none has finished takes UBP2's pace after the switch; a baseline
    # with none finished has no pace after it (MBP's finished run is MBP's own)
    for label in ("ubp2-novelty", "horizon-5", "pebble"):
        _run_folder(results / "door-close-v3" / label / "seed1", asking, 100_000, **settings)

    assert main(["bench", "status", "--results", str(results)]) == 0
    rows = {tuple(line.split()[:3]): line.split() for line in capsys.readouterr().out.splitlines()}
    # 34,000 steps to the switch at 1.00 h per 10k, then 51,000 at 0.20: 3.40 + 1.02 = 4.4 h
    assert rows["door-close-v3", "ubp2", "1"][-5:] == ["1.50", "1.00", "0.20", "4.4", "h"]
    assert rows["door-close-v3", "ubp2-novelty", "1"][-5:] == ["1.50", "1.00", "0.20", "4.4", "h"]
    assert rows["door-close-v3", "horizon-5", "1"][-5:] == ["1.50", "1.00", "0.20", "4.4", "h"]
    # 85,000 steps at 1.00 h per 10k
    assert rows["door-close-v3", "pebble", "1"][-5:] == ["1.50", "1.00", "-", "8.5", "h"]
    assert rows["door-close-v3", "ubp2@mistake", "0"][-3:] == ["-", "0.30", "-"]  # finished
    # 40,000 steps at 0.10 h per 10k; no pace after the switch is shown for it
    assert rows["door-close-v3", "ubp2", "2"][-4:] == ["0.10", "-", "0.4", "h"]


def test_reevaluate_replays_kept_checkpoints_as_the_trainer_evaluates_and_resumes(tmp_path):
    results, out = tmp_path / "results", tmp_path / "again"
    grid = _toy_grid(methods=("ubp2",), more_options=" --keep-checkpoints")
    assert run_local(grid.pending(results), results, 1, 1) == {grid.jobs[0]: 0}
    run = grid.jobs[0].folder(results)
    kept = sorted(int(p.name[3:]) for p in (run / "checkpoints").glob("env*"))
    assert kept and kept[-1] == 300
    trainer = [r for r in csv.DictReader((run / "metrics.csv").open()) if r["eval_success"]]
    # The trainer's last evaluation (its 2nd) used goals seeded 0 + 10,000 + 1 and 5 episodes
    # (the toy task's setting): the same goals and count must give the same figures.
    args = ["bench", "reevaluate", "--results", str(results), "--tasks", "toy-reach",
            "--methods", "ubp2", "--seeds", "0", "--episodes", "5", "--goal-seed", "10001",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    path = out / "toy-reach" / "ubp2" / "seed0.csv"
    rows = list(csv.DictReader(path.open()))
    assert [int(r["env_step"]) for r in rows] == kept
    last = rows[-1]
    assert last["episodes"] == "5" and float(last["success"]) == int(last["successes"]) / 5
    assert float(last["success"]) == float(trainer[-1]["eval_success"])
    assert float(last["mean_return"]) == pytest.approx(float(trainer[-1]["eval_return"]), abs=0.06)
    # done checkpoints are not evaluated again
    stamp = path.stat().st_mtime_ns
    assert main(args) == 0 and path.stat().st_mtime_ns == stamp
    # a run without kept checkpoints is a one-line error
    assert main([*args[:7], "mbp", *args[8:]]) == 2
    # --act: the same checkpoints with π throughout, planning throughout (past the seed
    # steps), and π's sampled actions throughout, each in its own folder; the trainer's own
    # figures are where it acted the same way
    acts = ("policy", "plan", "sample", "sample-again")
    for act in acts:
        assert main([*args[:-1], str(tmp_path / act), "--act", act.split("-")[0]]) == 0
    acted = {
        act: list(csv.DictReader((tmp_path / act / "toy-reach" / "ubp2" / "seed0.csv").open()))
        for act in acts
    }
    assert [r["phase"] for r in acted["policy"]] == ["policy"] * len(kept)
    assert [r["phase"] for r in acted["sample"]] == ["policy"] * len(kept)
    # π's noise is drawn from the goal seed: the same figures again (what it acts with is
    # tested in tests/agent/test_training.py)
    figures = {a: [(r["successes"], r["mean_return"]) for r in acted[a]] for a in acts}
    assert figures["sample"] == figures["sample-again"]
    assert [r["phase"] for r in acted["plan"]] == ["plan" if s > 100 else "policy" for s in kept]
    for row in rows:
        same = acted[row["phase"]][[int(r["env_step"]) for r in rows].index(int(row["env_step"]))]
        assert (same["success"], same["mean_return"]) == (row["success"], row["mean_return"])
    assert acted["policy"][-1]["mean_return"] != acted["plan"][-1]["mean_return"]


def test_report_adds_the_reevaluated_table(tmp_path):
    results, again = tmp_path / "results", tmp_path / "again"
    _fake_run(results, "door-close-v3", "ubp2", 0, [0.0, 1.0])
    for seed, (a, b) in enumerate([(0.5, 1.0), (0.25, 0.0), (0.75, 1.0)]):
        folder = again / "door-close-v3" / "ubp2"
        folder.mkdir(parents=True, exist_ok=True)
        rows = [
            f"{s},policy,20,{int(v * 20)},{v:.3f},1.0,1.0" for s, v in ((50_000, a), (60_000, b))
        ]
        (folder / f"seed{seed}.csv").write_text(
            "env_step,phase,episodes,successes,success,mean_return,wall_s\n" + "\n".join(rows)
        )
    lines = build(results, None, reps=300, reevaluated=again).splitlines()
    assert "| task | method | seeds | 50k | 60k |" in lines
    row = next(line for line in lines if line.startswith("| door-close-v3 | ubp2 | 3 | 0."))
    # 3 seeds: the IQM is the mean, 0.50 at 50k and 0.67 at 60k; CIs lie within the values
    assert row.startswith("| door-close-v3 | ubp2 | 3 | 0.50 [0.25, 0.75] | 0.67 [")
    assert any("20 evaluation episodes per point" in line for line in lines)
    assert not any("Re-evaluated" in line for line in build(results, None, reps=300).splitlines())


def test_unknown_method_is_a_one_line_error(tmp_path, capsys):
    code = main(["bench", "learning", "--methods", "nope", "--results", str(tmp_path)])
    assert code == 2 and "unknown method 'nope'" in capsys.readouterr().err
    code = main(["bench", "reevaluate", "--methods", "ubp2", "rune@mistake", "--act", "plan"])
    assert code == 2 and "(rune@mistake do not)" in capsys.readouterr().err


@pytest.mark.skipif(
    not os.environ.get("UBP2_REQUIRE_RAY") and importlib.util.find_spec("ray") is None,
    reason="Ray is an optional extra (pip install 'ubp2[ray]'); make test requires it",
)
def test_ray_executor_on_a_local_ray_instance(tmp_path):
    # Through the command, in its own process: a Ray driver left in the test process would
    # compete with torch's threads in every later test.
    results, workers = tmp_path / "results", tmp_path / "worker"
    grid = _toy_grid(methods=("mbp",), env_steps=200)
    args = ["bench", "learning", "--executor", "ray", "--worker-results", str(workers),
            "--tasks", "toy-reach", "--methods", "mbp", "--seeds", "0", "--env-steps", "200",
            "--budget", "10", "--queries-per-round", "10", "--round-every-env-steps", "100",
            "--train-options", TOY_OPTIONS, "--results", str(results)]  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "agent.cli", *args], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "submitted: toy-reach mbp seed 0" in done.stdout
    # the worker trained in its own folder; the files came back into the results folder
    assert (workers / "toy-reach" / "mbp" / "seed0" / "checkpoint").is_dir()
    assert load(results).runs[0].env_steps == 200 and grid.pending(results) == []


def test_reevaluate_refuses_to_plan_with_a_model_free_method(tmp_path, capsys):
    args = ["bench", "reevaluate", "--results", str(tmp_path), "--tasks", "door-close-v3"]
    code = main([*args, "--methods", "ubp2", "pebble@mistake", "--seeds", "0", "--act", "plan"])
    assert code == 2
    assert "--act plan needs methods that plan (pebble@mistake do not)" in capsys.readouterr().err


def test_status_takes_the_recent_pace_within_the_phase_and_seed_steps_at_the_planning_pace(
    tmp_path, capsys
):
    results = tmp_path / "results"
    settings = SWITCH_AT_49K
    # a finished run: planning at 0.50 h per 10k env steps, then 0.20 after its switch
    done = [(5_000, 0.0, "plan", ""), (45_000, 7200.0, "plan", "0.0"),
            (50_000, 9000.0, "policy", ""), (100_000, 12_600.0, "policy", "1.0")]  # fmt: skip
    _run_folder(results / "door-close-v3" / "ubp2" / "seed0", done, 100_000, done=True)
    # still in its random seed steps, at 0.06 h per 10k: 45,000 steps to the switch at the
    # finished run's 0.50 and 51,000 after it at 0.20 give 2.25 + 1.02 = 3.3 h
    seeding = [(2_000, 40.0, "seed", ""), (4_000, 80.0, "seed", "")]
    _run_folder(results / "door-close-v3" / "ubp2" / "seed1", seeding, 100_000, **settings)
    # just past the seed steps: the recent pace is the planning time since the last seed row
    # (2,000 env steps in 360 s: 0.50 h per 10k), not averaged with the fast seed steps
    started = [(2_000, 40.0, "seed", ""), (4_000, 80.0, "seed", ""), (6_000, 440.0, "plan", "")]
    _run_folder(results / "door-close-v3" / "ubp2" / "seed2", started, 100_000, **settings)

    assert main(["bench", "status", "--results", str(results)]) == 0
    rows = {tuple(line.split()[:3]): line.split() for line in capsys.readouterr().out.splitlines()}
    assert rows["door-close-v3", "ubp2", "1"][-4:] == ["0.06", "0.20", "3.3", "h"]
    # 43,000 steps at 0.50 and 51,000 at 0.20: 2.15 + 1.02 = 3.2 h
    assert rows["door-close-v3", "ubp2", "2"][-4:] == ["0.50", "0.20", "3.2", "h"]
