"""The closed loop listens: a contact shows up as core in the estimate made right after it.

An estimator is trained here for 80 steps on fresh tiny cores (32 px), then Greedy,
which collides wherever the estimate is wrong, cuts the eval and OOD cores in the geometric env.
With pixel-centre targets only about half of the contact pixels were core in training, and in
closed loop 1 of 70 contacts registered (issue #16; 0 of 75 here); with covering targets 75 of 75.
"""

from __future__ import annotations

import numpy as np
import pytest

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.evaluation.closed_loop import LoopConfig, estimator_fn, run_episodes
from ninja_cli.evaluation.envs.geometric import GeometricEnv
from ninja_cli.evaluation.episode_metrics import contact_registration
from ninja_cli.evaluation.methods.greedy import GreedyMethod
from ninja_cli.learning import estimation
from ninja_cli.learning.nets.training import TrainConfig
from ninja_cli.store import Store
from tests.test_precision import trained_unet


@pytest.fixture(scope="module")
def estimator(tiny_store: Store) -> tuple[estimation.Estimator, CoreSet]:
    cores = CoreSet(tiny_store.open("cores@latest"))
    config = TrainConfig(epochs=1, steps_per_epoch=80, batch_size=16, lr=2e-3, precision="fp32")
    net = trained_unet(cores, config, extra_cores=60)
    return estimation.Estimator(net, cores.image, precision="fp32"), cores


def test_a_contact_is_core_in_the_next_estimate(estimator) -> None:
    est, cores = estimator
    indices = cores.indices("eval") + cores.indices("ood") + cores.train_indices()
    contours = [cores.contour(i) for i in indices]
    episodes = run_episodes(
        GreedyMethod(cores.image, cores.scene),
        GeometricEnv(cores.scene),
        estimator_fn(est, cores.image),
        contours,
        cores.scene,
        LoopConfig(max_moves=120),
    )
    counts = np.array([contact_registration(ep, cores.image) for ep in episodes])
    registered, contacts = counts.sum(0)
    assert contacts >= 10, "Greedy should collide on tiny cores it cannot see"
    assert registered / contacts >= 0.95, f"{registered} of {contacts} contacts registered"
