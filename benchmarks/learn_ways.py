"""The time per training step of each way to learn with the filter against ``env``, measured in one process.

    python benchmarks/learn_ways.py [--iterations 4] [--repeats 3] [--obs all] [--filter-dt 0.5] [--write]
    python benchmarks/learn_ways.py --quick                                                  # a tiny check

Each way's learner is built by the trainer's own parts (``conf/train.yaml`` composed with ``learn=<way>`` and its
filter: ``lagrangian`` with ``rta=off``, the others with ``rta=on`` and ``rta.filter_dt`` the study's (0.5 s inside
the hold; ``--filter-dt 0``: once a step); :func:`inspection.trainer.build`), then
``--iterations`` iterations are collected and learned from (GAE, the cost GAE and λ's step for ``lagrangian``,
``ppo_update``: for ``layer`` the backward pass through the QP's active set). An off-policy way (``sac_layer``:
``learn.learner=sac learn=layer``, no warm-up) collects the same batch, extends its replay buffer and times
``--gradient-steps`` of its updates (the projection inside both critics under ``layer``): its update per env step is
that time per gradient step × ``sac.updates_per_step``. The ways take turns (env, replace, ..., env, ...)
``--repeats`` times so that a slow stretch of a shared machine hits them all; per way the median seconds per env
step of collection, of the update and of both, and their ratio to ``env``'s.
``--write`` writes ``results/learn_ways.json`` (only on a quiet machine: the ratios are what it is for).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
WAYS = ("env", "replace", "layer", "lagrangian", "sac_layer", "td3_layer")
QUICK = ["ppo.num_envs=8", "ppo.batch_size=256", "ppo.minibatch_size=128", "ppo.epochs=1", "env.max_steps=40"]


def learner_of(way: str, obs: str, overrides: list[str], filter_dt: float = 0.0):
    """The way's trainer learner (env, networks, sampling, loss parts) from the composed train config."""
    from hydra import compose, initialize_config_dir

    import inspection.train  # noqa: F401  (registers the schemas and resolvers conf/train.yaml names)
    from inspection import schema, trainer
    from inspection.sac import OneDeputyOffPolicy
    from inspection.study import filter_in_training, learner_and_way

    rta, (learner, learn) = filter_in_training(way), learner_and_way(way)
    if rta == "on" and filter_dt > 0:
        overrides = [*overrides, f"rta.filter_dt={filter_dt}"]
    if learner != "ppo":
        overrides = [*overrides, f"learn.learner={learner}", "sac.warmup_steps=0"]
    with initialize_config_dir(config_dir=str(ROOT / "inspection" / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[f"+obs={obs}", "ppo=fast", f"learn={learn}", f"rta={rta}", *overrides])
    cfg = schema.checked(cfg, schema.TrainConfig)
    recipe = trainer.OneDeputy(cfg, {}) if learner == "ppo" else OneDeputyOffPolicy(cfg, {})
    return trainer.build(recipe, torch.device("cpu"), seed=0), cfg


def time_iterations(learner, cfg, iterations: int, gradient_steps: int) -> dict[str, float]:
    """Median seconds per env step over ``iterations`` iterations (the first, warm-up, dropped when there are more)."""
    from inspection.collect import rollouts
    from inspection.ppo import ppo_update
    from inspection.sac import OffPolicyLearner, off_policy_update, transitions
    from inspection.trainer import curriculum_step

    batch = cfg.ppo.batch_size
    collect, update = [], []
    batches = rollouts(learner.env, learner.sampling, batch, iterations * batch,
                       curriculum_step(learner.env, learner.curriculum))
    tick = time.perf_counter()
    for data in batches:
        collect.append((time.perf_counter() - tick) / batch)
        tick = time.perf_counter()
        if isinstance(learner, OffPolicyLearner):
            learner.buffer.extend(transitions(data, learner.layer))
            learner.collected += batch
            measured = False  # as the trainer: the alias diagnostic on an iteration's first actor step
            for _ in range(gradient_steps):
                measured |= "alias" in off_policy_update(learner, diagnose=not measured)
            update.append((time.perf_counter() - tick) / gradient_steps * cfg.sac.updates_per_step)
        else:
            with torch.no_grad():
                learner.advantages(data)
            ppo_update(data.reshape(-1), learner, cfg.ppo)
            update.append((time.perf_counter() - tick) / batch)
        tick = time.perf_counter()
    keep = slice(1, None) if iterations > 1 else slice(None)
    collect, update = collect[keep], update[keep]
    return {"collect_s": statistics.median(collect), "update_s": statistics.median(update),
            "step_s": statistics.median(c + u for c, u in zip(collect, update))}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=4, help="iterations per way and repeat (>= 1)")
    parser.add_argument("--repeats", type=int, default=3, help="turns of the ways (>= 1)")
    parser.add_argument("--obs", default="all", choices=["none", "all"])
    parser.add_argument("--gradient-steps", type=int, default=64, help="an off-policy way's timed updates per iteration")
    parser.add_argument("--filter-dt", type=float, default=0.5, help="s: the filter inside the hold (0: once a step)")
    parser.add_argument("--quick", action="store_true", help="tiny batches, 2 iterations, 1 repeat: a check, not a timing")
    parser.add_argument("--write", action="store_true", help="write results/learn_ways.json (a quiet machine only)")
    args = parser.parse_args(argv)
    for name in ("iterations", "repeats", "gradient_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.quick and args.write:
        parser.error("--quick is a check, not a timing: leave out --write")
    overrides = QUICK if args.quick else []
    iterations, repeats, steps = (2, 1, 2) if args.quick else (args.iterations, args.repeats, args.gradient_steps)
    torch.set_num_threads(1)
    learners = {way: learner_of(way, args.obs, overrides, args.filter_dt) for way in WAYS}
    times: dict[str, list[dict]] = {way: [] for way in WAYS}
    for _ in range(repeats):
        for way, (learner, cfg) in learners.items():
            times[way].append(time_iterations(learner, cfg, iterations, steps))
    medians = {way: {k: statistics.median(t[k] for t in each) for k in each[0]} for way, each in times.items()}
    result = {"obs": args.obs, "filter_dt": args.filter_dt, "preset": "fast" + (" (quick)" if args.quick else ""), "iterations": iterations,
              "repeats": repeats, "gradient_steps": steps, "batch_size": learners["env"][1].ppo.batch_size, "seconds_per_step": medians,
              "ratio_to_env": {way: {k: m[k] / medians["env"][k] for k in m} for way, m in medians.items()}}
    print(f"{'way':11s} {'collect µs/step':>16s} {'update µs/step':>15s} {'total µs/step':>14s} {'× env':>6s}")
    for way, m in medians.items():
        print(f"{way:11s} {1e6 * m['collect_s']:16.1f} {1e6 * m['update_s']:15.1f} {1e6 * m['step_s']:14.1f} "
              f"{result['ratio_to_env'][way]['step_s']:6.2f}")
    if args.write:
        from inspection.results import write_results

        print(f"wrote {write_results(ROOT / 'results' / 'learn_ways.json', result)}")
    return result


if __name__ == "__main__":
    main()
