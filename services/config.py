"""The run's configuration: one pydantic model, from a TOML/YAML file plus CLI overrides."""

from __future__ import annotations

import copy
import json
import textwrap
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializeAsAny,
    ValidationError,
    field_validator,
    model_validator,
)

from pigps.config import AlgorithmConfig
from pigps.tasks.options import PointMassOptions
from pigps.tasks.registry import TaskDefinition, preset, read_options, task_definition
from proto.keys import check_name
from proto.settings import DEFAULT_ENDPOINT, ZenohSettings

if TYPE_CHECKING:  # torch is imported where a policy is made, not with the config
    from pigps.policy import GlobalPolicy


class ServiceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    lease_s: float = Field(
        120.0, gt=0, description="A leased job not submitted within this long is re-queued."
    )
    query_timeout_s: float = Field(30.0, gt=0, description="Timeout of one worker request.")
    max_message_mb: float = Field(64.0, gt=0, description="Largest message the learner decodes.")
    pi2_process: bool = Field(
        False,
        description=(
            "Run the learner's PI² steps in a child process, so that they leave the "
            "interpreter lock to the threads that answer leases and take batches (the "
            "same numbers; for many workers: docs/benchmarks.md)."
        ),
    )
    linger_s: float = Field(
        2.0,
        ge=0,
        description=(
            "How long at most the learner keeps answering 'done' after the last "
            "iteration; it stops sooner once every worker has left."
        ),
    )
    divergence_factor: float = Field(
        100.0,
        gt=1,
        description=(
            "Warn when the sampled policy's mean cost is this many times the "
            "initialisation's (its iterations' mean cost; the first iteration's without one)."
        ),
    )
    divergence_iterations: int = Field(
        2, ge=1, description="... for this many iterations in a row."
    )
    stop_on_divergence: bool = Field(
        False, description="Stop the run (the learner exits 1) when it diverges, not only warn."
    )
    audit_fraction: float = Field(
        0.05,
        ge=0,
        le=1,
        description=(
            "Jobs run again by another worker and compared bit for bit (0: no audits); "
            "a worker whose batch differs from the learner's own run is quarantined."
        ),
    )
    requests_per_s: float = Field(
        200.0,
        gt=0,
        description=(
            "Requests a second one worker may make (bursts of twice that); more are refused "
            "unread. An honest worker polls for jobs at 20 a second at most."
        ),
    )
    idle_polls_per_s: float = Field(
        100.0,
        gt=0,
        description=(
            "Requests a second that all idle workers together make for a job: each waits "
            "workers / this seconds (0.05 to 1) before it asks again, or until the learner "
            "publishes a new policy."
        ),
    )
    keep_checkpoints: int | None = Field(
        None,
        ge=1,
        description=(
            "Keep only this many newest checkpoints (and every keep_every-th); "
            "None keeps every iteration's (what per-iteration evaluations need)."
        ),
    )
    keep_every: int = Field(
        0, ge=0, description="With keep_checkpoints: also keep every N-th iteration's (0: none)."
    )
    tensorboard: bool = Field(
        False,
        description=(
            "Also write the per-iteration metrics as TensorBoard events in RUN_DIR/"
            "tensorboard, at the environment steps sampled so far (needs .[tensorboard])."
        ),
    )
    fit_threads: Annotated[int, Field(ge=1)] | Literal["auto"] = Field(
        "auto",
        description=(
            "Torch intra-op threads of the learner's supervised fit (the rest of the "
            "learner runs on one). 'auto': 2 on any host, as the workers wait while the "
            "learner fits, but 1 with stale sampling, whose fit runs beside the rollouts. "
            "The door's and bottle's fits give the same weights at 1 and 2, Pusher's "
            "differ in the last bits, so the count is fixed, not the host's. Set 1 for "
            "learners that share a host."
        ),
    )
    blas_threads: int = Field(
        1,
        ge=1,
        description=(
            "numpy's BLAS threads in the learner (its LQR steps, dynamics fits and PI² "
            "steps), fixed so that a run's numbers do not depend on the host's core count "
            "or OMP_NUM_THREADS: the thread count changes a BLAS result's last bits. One "
            "was also the faster on 2 cores beside two workers (docs/benchmarks.md). "
            "Workers always run on one."
        ),
    )
    samples_per_job: Annotated[int, Field(ge=1)] | Literal["auto"] | None = Field(
        "auto",
        description=(
            "Split each instance's samples into jobs of at most this many, so that more "
            "workers than instances share an iteration; the learner joins the pieces "
            "before the PI² step, which sees the very same samples. 'auto': "
            "floor(live workers / instances) jobs an instance once that is 2 or more, "
            "and with fewer workers than instances the instances left over once each "
            "has its whole jobs split into a piece a worker where they can be (5 on 2 "
            "workers: 2 whole jobs and half an instance each); state-based runs without "
            "stale sampling. null: one job per instance."
        ),
    )


class VisionConfig(BaseModel):
    """The pre-training of the vision layers (`pigps pretrain`); the camera's image size
    is a task option (camera_height, camera_width)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    object_images: int = Field(
        1800,
        ge=0,
        description="Pre-training images of the object at random poses (paper: 1,813 door).",
    )
    task_images: int = Field(
        12000,
        ge=0,
        description="Pre-training images of the demonstrations under noise (paper: 15,150 door).",
    )
    held_out: float = Field(
        0.1, gt=0, lt=1, description="Fraction of the images never trained on, to measure error."
    )
    epochs: int = Field(16, ge=1, description="Pre-training epochs.")
    batch_size: int = Field(32, ge=1, description="Pre-training minibatch size.")
    lr: float = Field(0.05, gt=0, description="SGD learning rate (momentum 0.9).")
    offset_weight: float = Field(
        0.0,
        ge=0,
        description=(
            "Weight of an auxiliary pre-training target, off at 0 (the paper's loss): each "
            "triple's second and third points relative to its first (the object's turn, the "
            "hand's orientation), 12 more outputs of the linear head, dropped after "
            "pre-training. A turn is a small share of the points' loss (docs/vision.md)."
        ),
    )
    dtype: Literal["float32", "bfloat16", "auto"] = Field(
        "float32",
        description=(
            "The arithmetic of pre-training's forward and backward passes: bfloat16 runs "
            "them under torch's autocast (the weights, SGD and the loss stay float32), "
            "faster on a device with bfloat16 instructions and slower on one without; "
            "auto: bfloat16 where the device has them. The frozen layers then compute in "
            "`task_options.vision_precision` as before."
        ),
    )
    divergence_retries: int = Field(
        2,
        ge=0,
        description=(
            "When pre-training diverges (its loss or held-out error not finite, or both "
            "held-out errors after epoch 4 no lower than after epoch 1), train again from "
            "the start at half the learning rate, up to this many times; "
            "RUN_DIR/pretrain/summary.json records each try. 0: stop with the error. A "
            "pre-training that does not diverge is the same whatever this is."
        ),
    )
    threads: int = Field(
        2,
        ge=1,
        description=(
            "Torch threads of pre-training on the CPU. The layers' last bits depend on the "
            "count, so it is fixed, not the host's core count: the same seed gives the same "
            "layers on a host of any size (more threads train faster, and otherwise)."
        ),
    )
    seed: int | None = Field(
        None,
        ge=0,
        description="Seed of the images, the split and the network; unset: the run's "
        "algorithm.seed, so that a run's seed covers its vision layers too.",
    )


class RunConfig(BaseModel):
    """Everything a run needs; saved as `config.json` in the run directory."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    run_id: str = Field("default", description="Names the run's keys: pigps/<run_id>/...")
    task: str = Field("pointmass", description="Task name (`pigps tasks` lists them).")
    # SerializeAsAny: saved with the task's own fields, not those of BaseModel (none).
    task_options: SerializeAsAny[BaseModel] = Field(
        default_factory=PointMassOptions,
        description="The task's options (pigps.tasks.options; `pigps config TASK` lists them).",
    )
    algorithm: AlgorithmConfig = Field(default_factory=AlgorithmConfig)
    service: ServiceConfig = Field(default_factory=ServiceConfig)
    vision: VisionConfig = Field(default_factory=VisionConfig)
    learner_zenoh: ZenohSettings = Field(
        default_factory=lambda: ZenohSettings(listen=[DEFAULT_ENDPOINT]),
        description="The learner's session (listens by default).",
    )
    worker_zenoh: ZenohSettings = Field(
        default_factory=lambda: ZenohSettings(connect=[DEFAULT_ENDPOINT]),
        description="The workers' sessions (connect to the learner by default).",
    )

    @field_validator("run_id")
    @classmethod
    def _run_id(cls, v: str) -> str:
        return check_name("run id", v)

    @model_validator(mode="before")
    @classmethod
    def _typed_task_options(cls, data: Any) -> Any:
        """task_options as the task plugin's own model."""
        if isinstance(data, dict):
            task = data.get("task", cls.model_fields["task"].default)
            data = {**data, "task_options": read_options(task, data.get("task_options", {}))}
        return data

    @model_validator(mode="after")
    def _split_jobs_sample_one_policy(self) -> RunConfig:
        # A stale job still queued after the fit samples the new policy instead: the
        # pieces of one instance would sample two policies.
        if isinstance(self.service.samples_per_job, int) and self.algorithm.stale_sampling:
            raise ValueError(
                "service.samples_per_job and algorithm.stale_sampling do not go together: "
                "the pieces of an instance could sample two policy versions"
            )
        return self

    @model_validator(mode="after")
    def _end_to_end_sees_features(self) -> RunConfig:
        if self.algorithm.policy.vision_training == "frozen":
            return self
        options = self.task_options
        if getattr(options, "observation", "state") != "vision":
            raise ValueError(
                "algorithm.policy.vision_training=end-to-end trains a camera policy's vision "
                "layers: it needs task_options.observation=vision"
            )
        # The pose and the hand's points relative to the grasp come through the pose head,
        # which the fit does not train: only the feature points can follow the layers.
        if getattr(options, "camera_input", "features") != "features" or getattr(
            options, "relative_points", False
        ):
            raise ValueError(
                "end-to-end vision training needs task_options.camera_input=features and "
                "relative_points=false: the policy must see the feature points alone"
            )
        return self

    @model_validator(mode="after")
    def _task_cost_is_declared(self) -> RunConfig:
        if self.algorithm.lqr.cost_model == "task" and self.task_definition().spec.cost is None:
            raise ValueError(
                f"algorithm.lqr.cost_model=task: task {self.task} declares no cost "
                "(TaskSpec.cost, docs/own_task.md); use cost_model=fitted"
            )
        return self

    def task_definition(self) -> TaskDefinition:
        """The run's task as the algorithm sees it: spec, fixed instances, controllers."""
        return task_definition(self.task, self.task_options, self.algorithm.initial_variance)

    def fit_thread_count(self) -> int:
        """The learner's torch threads under service.fit_threads."""
        if self.service.fit_threads != "auto":
            return int(self.service.fit_threads)
        return 1 if self.algorithm.stale_sampling else 2

    def may_split_jobs(self) -> bool:
        """Whether service.samples_per_job=auto may split this run's jobs: not a camera
        run's (its pieces' feature points may differ from the whole job's in the last
        bits) nor with stale sampling (an instance's pieces could sample two policies)."""
        camera = getattr(self.task_options, "observation", "state") == "vision"
        return not camera and not self.algorithm.stale_sampling

    def end_to_end(self) -> bool:
        """Whether the global policy trains its own vision layers."""
        return self.algorithm.policy.vision_training == "end-to-end"

    def new_policy(self) -> GlobalPolicy:
        """An untrained global policy of this run's shape, with vision layers of its own
        where they are trained end-to-end (what its checkpoints' policy arrays load into)."""
        from pigps.policy import GlobalPolicy
        from pigps.vision import FeatureNet

        spec = self.task_definition().spec
        pc = self.algorithm.policy
        policy = GlobalPolicy.for_task(spec, pc.hidden, pc.time_input)
        if self.end_to_end():
            policy.attach_vision(FeatureNet(), bool(self.task_options.first_image))
        return policy


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for p in parents:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ValueError(f"override {dotted!r}: {p!r} is not a section")
    node[leaf] = value


def parse_override(text: str) -> tuple[str, Any]:
    """'algorithm.epsilon=0.5' -> ('algorithm.epsilon', 0.5); values are JSON or plain strings."""
    if "=" not in text:
        raise ValueError(f"override {text!r} is not KEY=VALUE")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def _user_tree(path: Path | None, overrides: list[str] | None) -> dict[str, Any]:
    """What the user wrote: the file (TOML, YAML or JSON) with the KEY=VALUE overrides."""
    tree: dict[str, Any] = {}
    if path is not None:
        text = path.read_text()
        if path.suffix == ".toml":
            loaded = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            loaded = yaml.safe_load(text) or {}
        elif path.suffix == ".json":
            loaded = json.loads(text)
        else:
            raise ValueError(f"config {path}: use .toml, .yaml or .json")
        if not isinstance(loaded, dict):
            raise ValueError(f"config {path}: not a table of settings")
        tree = loaded
    for item in overrides or []:
        _set_path(tree, *parse_override(item))
    return tree


def named_task(path: Path | None, overrides: list[str] | None) -> str | None:
    """The task the user's file or overrides name, if they name one."""
    task = _user_tree(path, overrides).get("task")
    return task if isinstance(task, str) else None


CAMERA_RUNS = "camera_runs"  # a preset's settings for camera runs (load_config)


def load_config(
    path: Path | None = None, overrides: list[str] | None = None, base: dict | None = None
) -> RunConfig:
    """Defaults <- `base` <- the file (TOML or YAML) <- KEY=VALUE overrides.

    A preset's `camera_runs` tree (`base`) is what changes for a camera run: it applies,
    under the file and the overrides, where they leave `task_options.observation` at
    "vision"."""
    tree: dict[str, Any] = json.loads(json.dumps(base or {}))
    camera = tree.pop(CAMERA_RUNS, None)
    user = _user_tree(path, overrides)
    _merge(tree, user)
    if camera and tree.get("task_options", {}).get("observation") == "vision":
        _merge(tree, camera)
        _merge(tree, user)  # the user's own settings still win
    return RunConfig.model_validate(tree)


def resolve_config(
    path: Path | None = None, overrides: list[str] | None = None, task: str | None = None
) -> RunConfig:
    """A run's configuration, as every command that starts a run resolves it: the
    defaults <- the task's preset (pigps/tasks/presets.py) <- the file <- the overrides.

    The task is `task` (`pigps train TASK`) or else the one the file or the overrides
    name (default: pointmass); ValueError if they name another than `task`.
    """
    tree = _user_tree(path, overrides)
    named = tree.get("task")
    if task is not None and named is not None and named != task:
        raise ValueError(f"the config names task {named!r}, the command {task!r}")
    task = task or named or RunConfig.model_fields["task"].default
    return load_config(path, overrides, base=preset(task))  # ValueError: unknown task


def config_errors(exc: ValidationError) -> str:
    """A pydantic error as one line: `where: what; where: what`."""
    return "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())


def _merge(into: dict, other: dict) -> None:
    """Merge `other` into `into`, copying: `into` never shares a dict with `other`, so a
    later merge into `into` cannot change `other` (load_config merges the user's tree twice)."""
    for k, v in other.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = copy.deepcopy(v)


def save_config(config: RunConfig, run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "config.json"
    path.write_text(config.model_dump_json(indent=2))
    return path


def _toml_value(value: Any) -> str | None:
    """A TOML literal for a plain value; None for what TOML cannot say (null)."""
    if value is None:
        return None
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, tuple):
        value = list(value)
    return json.dumps(value)  # JSON's strings, numbers, booleans and arrays are TOML's too


def describe(config: BaseModel, section: str = "") -> str:
    """`config` as a TOML file, every setting with its description as a comment above
    it; settings without a value are commented out. Loads back as the same config."""
    lines: list[str] = []
    nested: list[tuple[str, BaseModel]] = []
    for name, field in type(config).model_fields.items():
        value = getattr(config, name)
        if isinstance(value, BaseModel):
            nested.append((name, value))
            continue
        if field.description:
            lines += [f"# {line}" for line in textwrap.wrap(field.description, 86)]
        literal = _toml_value(value)
        lines.append(f"{name} = {literal}" if literal is not None else f"# {name} = (unset)")
    text = "\n".join(lines)
    if section:
        text = f"[{section}]\n{text}" if text else f"[{section}]"
    for name, value in nested:
        text += "\n\n" + describe(value, f"{section}.{name}" if section else name)
    return text
