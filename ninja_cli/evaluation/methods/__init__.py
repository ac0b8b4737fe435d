"""Cutting methods the closed loop can run: RoboNinja, its non-adaptive variant and the
paper's baselines, behind one interface (`methods.base.Method`)."""
