"""Rollout workers: simulation, scripted demonstrations, the rollout loop, the worker process."""
