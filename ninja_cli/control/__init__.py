"""Running cutting policies: kinematic rollouts now; the closed-loop executor builds on them."""
