"""Learning: PPO (the paper's method), the DQN benchmark, evaluation, ONNX export, plots."""
