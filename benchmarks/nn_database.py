"""Why NN fails: its retrievals in closed loop, and what it does when it knows the true core.

    python benchmarks/nn_database.py --data-dir data                 # eval + OOD, both rules
    python benchmarks/nn_database.py --data-dir data --split eval --collision tip

Per collision rule, geometric env, the cores' eval and OOD splits: NN with the estimator (as
Table I runs it) and, as the reference in the same run, NN given the true core mask at every
step (an oracle estimator). The oracle is the most NN can do with the store's demo database:
if it fails too, the limit is the database (the paper retrieves from 300 demos), not the
estimate. Also printed: per episode, how many different demos were retrieved.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.datasets.models import load_network
from ninja_cli.evaluation.closed_loop import estimator_fn, run_episodes
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.evaluation.methods.nn import NNMethod, database_arrays
from ninja_cli.learning.estimation import Estimator
from ninja_cli.store import Store


class Traced(NNMethod):
    """NN that records which demo each episode retrieved at each step."""

    def reset(self, n_episodes: int) -> None:
        self.retrieved: list[set[int]] = [set() for _ in range(n_episodes)]

    def act(self, obs):
        for episode, index in zip(obs.episodes, self.retrieve(obs.mask), strict=True):
            self.retrieved[int(episode)].add(int(index))
        return super().act(obs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--cores", default="cores@latest")
    parser.add_argument("--demos", default="demos@latest")
    parser.add_argument("--estimator", default="estimator@latest")
    parser.add_argument("--split", default="eval,ood")
    parser.add_argument("--collision", default="blade,tip")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    store = Store(args.data_dir)
    cores = CoreSet(store.open(args.cores, expect_kind="cores"))
    demos = DemoSet(store.open(args.demos, expect_kind="demos"))
    estimator = Estimator(load_network(store.open(args.estimator, expect_kind="estimator")), cores.image)
    estimate = estimator_fn(estimator, cores.image)
    arrays = database_arrays(cores, demos)
    scene = cores.scene
    print(f"NN's database: {len(arrays['paths'])} demos of train cores ({demos.dataset.ref})")
    results = {}
    for rule in args.collision.split(","):
        for split in args.split.split(","):
            idx = cores.indices(split)
            contours = [cores.contour(i) for i in idx]
            truth = np.stack([cores.core_mask(i) for i in idx])
            row = {}
            for name in ("estimator", "oracle"):
                method = Traced(arrays["masks"], arrays["paths"], scene)
                if name == "estimator":
                    episodes = run_episodes(method, GeometricEnv(scene, rule), estimate, contours, scene)
                else:  # one batch per core, so the oracle's mask is that core's
                    episodes = []
                    retrieved = []
                    for k, contour in enumerate(contours):
                        episodes += run_episodes(
                            method,
                            GeometricEnv(scene, rule),
                            lambda contacts, threshold, mask=truth[k : k + 1]: mask,
                            [contour],
                            scene,
                        )
                        retrieved += method.retrieved
                    method.retrieved = retrieved
                done = [e.outcome == "complete" for e in episodes]
                row[name] = {
                    "completion": float(np.mean(done)),
                    "episodes": len(done),
                    "mean_demos_retrieved": float(np.mean([len(r) for r in method.retrieved])),
                }
            results[f"{rule}/{split}"] = row
            e, o = row["estimator"], row["oracle"]
            print(
                f"  {rule:5s} {split:4s} completion {e['completion']:.3f} with the estimator, "
                f"{o['completion']:.3f} with the true core (ratio {e['completion'] / max(o['completion'], 1e-9):.2f}); "
                f"demos retrieved per episode {e['mean_demos_retrieved']:.1f} / {o['mean_demos_retrieved']:.1f}"
            )
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
