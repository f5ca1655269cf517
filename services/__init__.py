"""pigps services: the learner, the local launcher, the CLI, checkpoints and metrics."""
