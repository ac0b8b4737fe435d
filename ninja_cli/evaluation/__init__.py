"""The closed loop and what it runs: environments (`envs`), methods (`methods`), the executor
(`closed_loop`), kinematic rollouts (`kinematic`) and the episode metrics. May import the shared
top-level modules, `geometry`, `sim`, `hardware`, `datasets` and `learning`; never `cli` or `stages`."""
