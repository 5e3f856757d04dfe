"""What each pass of UBP2's reward re-fit buys: held-out reward accuracy against passes.

From a run's checkpoint: ask the next round of queries (the agent's own selection, answered by
the run's teacher), then re-fit the reward ensemble as the trainer does after a round
(`UBP2Agent.train_reward`, up to `reward_epochs` passes, stopping at 97% training accuracy),
and after every `--every` passes measure the agreement with the true reward on the trainer's
500 held-out buffer pairs (the `reward_accuracy` of metrics.csv) and the seconds so far.

    .venv/bin/python benchmarks/reward_fit_epochs.py RUN_FOLDER --every 5 --threads 1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from agent.core.config import AgentConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.scratch_run import ask_one_round, resume_copy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run folder with a checkpoint/")
    parser.add_argument("--every", type=int, default=5, help="passes between measurements")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("/tmp/reward_fit_epochs"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base = AgentConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    config = replace(base, run=replace(base.run, threads=args.threads))
    trainer, feedback = resume_copy(
        args.run, args.out, config, base.run.teacher, teacher_seed=base.run.seed + 17
    )
    agent, buffer = trainer.agent, trainer.buffer
    ask_one_round(trainer, feedback)
    rows = [
        dict(epoch=0, train_accuracy=None, heldout=round(trainer._reward_accuracy(), 4), fit_s=0.0)
    ]
    print(json.dumps(dict(env_step=trainer.state.env_step, labels=len(agent.labels))))
    print(json.dumps(rows[0]), flush=True)
    spent, start = 0.0, time.perf_counter()

    def measure(epoch: int, accuracy: float) -> None:
        nonlocal spent, start
        spent += time.perf_counter() - start
        if epoch % args.every == 0 or accuracy > 0.97 or epoch == config.optim.reward_epochs:
            row = dict(
                epoch=epoch,
                train_accuracy=round(accuracy, 4),
                heldout=round(trainer._reward_accuracy(), 4),
                fit_s=round(spent, 1),
            )
            rows.append(row)
            print(json.dumps(row), flush=True)
        start = time.perf_counter()  # the held-out measurement is not the fit's time

    agent.train_reward(buffer, on_epoch=measure)
    result = dict(
        run=str(args.run),
        env_step=trainer.state.env_step,
        labels=len(agent.labels),
        teacher=base.run.teacher,
        threads=args.threads,
        rows=rows,
    )
    (args.out / "results.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
