"""Where a knife can cut, behind one interface (`envs.base.Env`): geometry, the MPM simulator,
and (deployment) the robot."""
