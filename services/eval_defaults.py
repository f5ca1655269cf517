"""The evaluations' defaults, importable without torch or mujoco (the CLI's options)."""

EVAL_POSES = 30  # the paper's number of test poses
EVAL_SEED = 2017  # seed of the test poses: training never draws from its stream
FINAL_SEED = 4242  # seed of the larger second test set of final policies; not EVAL_SEED
