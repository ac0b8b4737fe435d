"""The learning half: the state estimator (data, metrics, inference), tolerance augmentation,
imitation of the policy, the networks (`nets`) and the RL baseline (`rl`). May import the shared
top-level modules, `geometry`, `datasets`, `evaluation` (the RL env and validation roll out the
closed loop) and `store`; never `cli` or `stages`."""
