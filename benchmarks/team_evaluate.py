"""Deputy-episodes per second of evaluating a team of 3 against evaluating one deputy, in one process, through the one
evaluation (``inspection.evaluate.evaluate_runs``), with the filter off and on.

    python benchmarks/team_evaluate.py [--episodes 100] [--max-steps N] [--repeats 2] [--threads 1] [--out FILE]
    python benchmarks/team_evaluate.py --small          # 8 episodes of at most 60 steps, a check that it runs

The runs are the shipped NNCs (``inspection/policies``): the team of 3 (``team_3_all.pt``) and one deputy
(``best_all.pt``), each copied into a run folder of its own. Each evaluation is one ``evaluate_runs`` call (the same
episodes budget for both: ``--episodes`` episodes from the evaluation seed in the paper's env, one filter setting,
no figures, no export), timed whole in process time (less disturbed than wall time on a shared machine): reading the checkpoint, building the env, the episodes, the tables and files.
A rate is deputy-episodes per second (episodes × deputies / the fastest of ``--repeats`` calls, after a warm-up
call at 2 episodes of 5 steps; the cases take turns, each once a repeat); the printed ratio is the team's rate over the single deputy's. RTA on: the single
filter against each team mode. The absolute rates are for reference only (the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import tempfile
import time
from pathlib import Path

import torch

from inspection import POLICIES_DIR
from inspection.evaluate import EvaluationSettings, evaluate_runs
from inspection.results import write_results
from inspection.runs import composed_group

TEAM, SINGLE = "team_3_all.pt", "best_all.pt"
PAIRS = (("off", "off"), ("on", "decentralized"), ("on", "centralized"))  # (the single deputy's, the team's)


def run_folder(root: Path, name: str, policy: str) -> Path:
    (root / name / "checkpoints").mkdir(parents=True)
    shutil.copy(POLICIES_DIR / policy, root / name / "checkpoints" / "last.pt")
    return root / name


def timed(run: Path, setting: str, episodes: int, max_steps: int | None) -> tuple[float, float]:
    """(one evaluation's process time in s, the mean episode length in steps)."""
    env = composed_group("env", "paper")
    settings = EvaluationSettings(episodes=episodes, max_steps=max_steps, rta=(setting,), env=env, figures=False,
                                  export=False, progress=False)
    start = time.process_time()
    result = evaluate_runs(run, settings)
    seconds = time.process_time() - start
    if result["rows"]:
        return seconds, result["rows"][0]["length"]
    stored = json.loads((run / "team_evaluation" / "metrics.json").read_text())["settings"][setting]
    return seconds, stored["summary"]["length"]


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="episodes per evaluation (default 100)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode length cap (default: the env's, 1223)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--small", action="store_true", help="8 episodes of at most 60 steps, 1 repeat")
    parser.add_argument("--out", default=None, help="a results file to write (JSON; default: none)")
    args = parser.parse_args(argv)
    if args.small:
        args.episodes, args.max_steps, args.repeats = 8, 60, 1
    if args.episodes < 1 or args.repeats < 1 or (args.max_steps is not None and args.max_steps < 1):
        parser.error(f"--episodes, --repeats and --max-steps must be positive, got {args.episodes}, "
                     f"{args.repeats}, {args.max_steps}")
    torch.set_num_threads(args.threads)
    logging.getLogger("inspection").setLevel(logging.WARNING)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        team, single = run_folder(root, "team", TEAM), run_folder(root, "single", SINGLE)
        for run in (team, single):
            evaluate_runs(run, EvaluationSettings(episodes=2, max_steps=5, figures=False, export=False, progress=False))
        print(f"{args.episodes} episodes per evaluation, max_steps {args.max_steps or 'the env'}, {args.threads} "
              "thread(s); rate = deputy-episodes/s, ratio = the team's rate / the single deputy's")
        cases = {(run, setting) for single_setting, team_setting in PAIRS
                 for run, setting in ((single, single_setting), (team, team_setting))}
        best = {}
        for _ in range(args.repeats):  # in turns, so that a slow spell of the machine touches every case alike
            for case in sorted(cases, key=str):
                seconds, length = timed(*case, args.episodes, args.max_steps)
                best[case] = (min(seconds, best.get(case, (math.inf,))[0]), length)
        for single_setting, team_setting in PAIRS:
            (single_time, single_length), (team_time, team_length) = best[single, single_setting], best[team, team_setting]
            single_rate, team_rate = args.episodes / single_time, 3 * args.episodes / team_time
            row = {"single": single_setting, "team": team_setting, "single_rate": single_rate,
                   "team_rate": team_rate, "ratio": team_rate / single_rate, "single_seconds": single_time,
                   "team_seconds": team_time, "single_mean_length": single_length, "team_mean_length": team_length}
            rows.append(row)
            print(f"RTA {single_setting:3} vs team {team_setting:13}: single {single_rate:8.3g}/s "
                  f"({single_length:.0f} steps), team of 3 {team_rate:8.3g}/s ({team_length:.0f} steps): "
                  f"ratio {row['ratio']:.2f}", flush=True)
    if args.out:
        path = write_results(args.out, {"what": __doc__.split("\n")[0], "episodes": args.episodes,
                                        "max_steps": args.max_steps, "threads": args.threads,
                                        "repeats": args.repeats, "rows": rows})
        print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
