"""The paper's model-free RL baseline: a gymnasium env over the geometric cutting scene and SAC."""
