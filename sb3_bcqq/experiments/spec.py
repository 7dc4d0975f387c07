"""An experiment as a spec: a YAML file, validated on load, expanded into trials.

::

    name: noisy-expert
    env: CartPole-v1
    datasets: {kind: noisy_expert, size: [25, 50, 100], epsilon: 0.1, seeds: [0, 1, 2]}
    agents:
      vqc: {policy: VQCPolicy, learning_rate: 0.001, policy_kwargs: {angle_scaling: cartpole}}
      mlp4: {policy: MlpPolicy, learning_rate: 0.0003, policy_kwargs: {net_arch: [4, 4]}}
    seeds: [0, 1, 2]
    steps: 60000
    evaluation: {every: 1000, episodes: 10, seed: 1000}

Numbers are read as YAML 1.2 and JSON read them (``1e-3`` is a float; PyYAML alone makes it a string). Keys (``*``
required):

* ``name`` *: the experiment's name (without ``/``: it names a folder, as the agents' names do); ``env`` *: the
  gymnasium id the agents are evaluated in; ``env_kwargs``: its keyword arguments (rl-zoo's ``env_kwargs``, e.g.
  ``{sutton_barto_reward: true}``), for the datasets collected in it and every evaluation (``summary.threshold``,
  and ``early_stopping.threshold`` where it is used, are then needed: registered thresholds are for the registered
  env);
* ``datasets`` *: ``kind`` (``random``, ``noisy_expert``, ``minari``, ``file``), ``size`` (one or a list of transition
  counts; for ``minari`` and ``file`` the first ``size`` transitions, default all), ``seeds`` (dataset seeds: the
  collection seed of ``random`` and ``noisy_expert``; a list, or a mapping size -> list for a different number of
  datasets per size), ``epsilon`` (``noisy_expert`` only), ``id`` (``minari`` only: a Minari id or dataset folder),
  ``path`` (``file`` only: a ``.npz``, an SB3 ``ReplayBuffer``'s ``.pkl`` or a d3rlpy ``.h5`` file, relative to the
  spec), ``sample`` (``minari`` and ``file``: ``episodes`` or ``transitions``, each dataset seed drawing ``size`` of
  them from the stored dataset; needed for more than one dataset seed, which would otherwise all read the same first
  transitions); a ``minari`` or ``file`` dataset must be of the env's spaces; every list (sizes, seeds, a search's
  values) names each value once;
* ``agents`` *: name -> the keyword arguments of :class:`~sb3_bcqq.bcqq.bcqq.BCQQ` (``policy`` *, ``learning_rate``,
  ``policy_kwargs``, ...), plus optionally ``dataset_seeds`` (a subset of the datasets' seeds for this agent) and
  ``steps`` (its own budget); every configuration is checked on load (``BCQQ.check_arguments``,
  ``BCQQPolicy.check_options``, options its networks would ignore, and its policy built once on the env's spaces);
  ``activation_fn`` and ``optimizer_class`` are given by name (``Tanh``, ``RMSprop``: :mod:`sb3_bcqq.common.classes`),
  a ``learning_rate`` may be rl-zoo's linear schedule ``lin_X`` (:mod:`sb3_bcqq.common.schedules`);
* ``seeds`` *: training seeds; ``steps`` *: gradient steps per trial;
* ``evaluation``: ``every`` (steps between evaluations, default 1000), ``episodes`` (10), ``seed`` (1000: episode
  ``i`` is reset with ``seed + i``), ``test`` (optional: ``episodes`` and ``seed`` of a held-out evaluation of each
  trial's last model, at its stop or its last step, on reset seeds that neither the evaluations nor the early stopping
  use; where a spec has one, the summary's final scores are its scores, so that early stopping, which selects on the
  evaluations, is scored on episodes it never saw);
* ``early_stopping``: ``rule`` ``paper`` (stop when every episode of an evaluation reaches ``threshold``) or
  ``authors`` (one episode every ``every`` steps from fresh seeds, stop at the first that reaches ``threshold``),
  ``threshold`` (default 500, CartPole-v1's largest return: needed for other envs), ``every`` (``authors`` only: 50);
* ``search``: a grid over agent keyword arguments, ``agents`` (names, default all) and ``grid`` (dotted key ->
  list of values, e.g. ``policy_kwargs.output_lr_scale: [1, 10]``); every point is a configuration of its own;
* ``summary``: ``threshold`` (return counted as solved; default the env's registered ``reward_threshold``, 475 for
  CartPole-v1; needed for an env that registers none), ``bootstrap`` (resamples, default 2000);
* ``checkpoint_every``: evaluations between checkpoints of a trial (default 1: after every evaluation).
"""

from __future__ import annotations

import collections
import itertools
import json
import pathlib
import re
from dataclasses import dataclass, field
from typing import Any, cast

import yaml

from sb3_bcqq.common.yaml_files import load_yaml

DATASET_KINDS = ("random", "noisy_expert", "minari", "file")
_POLICIES = ("MlpPolicy", "VQCPolicy")
_RUNNER_KEYS = ("device", "tensorboard_log", "verbose", "seed")  # BCQQ arguments every trial sets itself
_FOLDER_NAME = re.compile(r"^(?!\.{1,2}$)[^/\\\0]+$")  # a spec's and its agents' names become folder names
EARLY_STOPPING_RULES = ("paper", "authors")
AUTHORS_SEED = 5000  # the authors' early-stopping episodes use fresh reset seeds 5000, 5001, ...
_ENV_ARGUMENTS = ("env_id", "env_kwargs")  # BCQQ arguments that the spec's env sets, the same for every trial
_KIND_KEYS = {  # dataset keys that some kinds read
    "epsilon": ("noisy_expert",),
    "id": ("minari",),
    "path": ("file",),
    "sample": ("minari", "file"),
}
TOP_KEYS = {
    "name",
    "env",
    "env_kwargs",
    "datasets",
    "agents",
    "seeds",
    "steps",
    "evaluation",
    "early_stopping",
    "search",
    "summary",
    "checkpoint_every",
    "description",
}
SPECS_DIR = pathlib.Path(__file__).parent / "specs"


class SpecError(ValueError):
    """A spec that cannot be run: the message names the file and the key."""


@dataclass(frozen=True)
class Trial:
    """One run of an experiment: one dataset, one agent configuration, one training seed.

    :param key: a unique, file-name-safe identifier
    """

    key: str
    agent: str
    config: str  # the search point's name ("default" without a search)
    overrides: dict  # the search point's values (dotted keys)
    dataset: dict  # kind, size, seed and the kind's settings
    seed: int
    steps: int
    kwargs: dict  # the BCQQ keyword arguments (policy included), after the overrides
    env: str
    evaluation: dict
    early_stopping: dict | None
    checkpoint_every: int
    env_kwargs: dict = field(default_factory=dict)  # the env's keyword arguments

    def as_dict(self) -> dict:
        """The trial's fields (``env_kwargs`` only where there are some: a trial of a spec without them is the same
        mapping whether or not a run knows the key)."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if not out["env_kwargs"]:
            del out["env_kwargs"]
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Trial:
        return cls(**data)


@dataclass
class ExperimentSpec:
    """A validated experiment spec (see the module docstring); :meth:`trials` expands it."""

    name: str
    env: str
    datasets: dict
    agents: dict
    seeds: list[int]
    steps: int
    evaluation: dict
    early_stopping: dict | None = None
    search: dict | None = None
    summary: dict = field(default_factory=dict)
    checkpoint_every: int = 1
    env_kwargs: dict = field(default_factory=dict)
    description: str = ""
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False)

    def sizes(self) -> list[int | None]:
        size = self.datasets.get("size")
        return [None] if size is None else (list(size) if isinstance(size, list) else [size])

    def configs(self, agent: str) -> list[tuple[str, dict]]:
        """The agent's configurations: ``("default", {})`` or one per grid point of the search."""
        search = self.search or {}
        if not search or agent not in search.get("agents", list(self.agents)):
            return [("default", {})]
        keys = list(search["grid"])
        out = []
        for values in itertools.product(*(search["grid"][k] for k in keys)):
            point = dict(zip(keys, values, strict=True))
            name = ",".join(f"{k.split('.')[-1]}={v}" for k, v in point.items())
            out.append((name, point))
        return out

    def trials(self) -> list[Trial]:
        """Every trial: datasets (sizes x seeds) x agents x configurations x training seeds, in that order."""
        out = []
        for size in self.sizes():
            for agent, settings in self.agents.items():
                settings = dict(settings)
                seeds = self.datasets.get("seeds", [0])
                seeds = seeds[size] if isinstance(seeds, dict) else seeds
                dataset_seeds = [s for s in settings.pop("dataset_seeds", seeds) if s in seeds]
                steps = int(settings.pop("steps", self.steps))
                for data_seed in dataset_seeds:
                    for config, overrides in self.configs(agent):
                        kwargs = _apply_overrides(settings, overrides)
                        for seed in self.seeds:
                            dataset = {k: v for k, v in self.datasets.items() if k not in ("size", "seeds")}
                            dataset.update(size=size, seed=int(data_seed))
                            out.append(
                                Trial(
                                    key=_key(agent, config, size, data_seed, seed),
                                    agent=agent,
                                    config=config,
                                    overrides=overrides,
                                    dataset=dataset,
                                    seed=int(seed),
                                    steps=steps,
                                    kwargs=kwargs,
                                    env=self.env,
                                    evaluation=dict(self.evaluation),
                                    early_stopping=None if self.early_stopping is None else dict(self.early_stopping),
                                    checkpoint_every=self.checkpoint_every,
                                    env_kwargs=dict(self.env_kwargs),
                                )
                            )
        keys = [t.key for t in out]
        twice = sorted(k for k, n in collections.Counter(keys).items() if n > 1)
        if twice:
            raise SpecError(
                f"{self.source}: two trials share the name {twice[0]} (a trial's name keeps only the letters, digits and "
                "'-_.=' of its search point); make the search values differ in those characters"
            )
        return out

    def fingerprint(self) -> str:
        """The spec's content, canonical (what ``--resume`` compares)."""
        return json.dumps(self.raw, sort_keys=True)


def _key(agent: str, config: str, size: int | None, data_seed: int, seed: int) -> str:
    safe = "".join(c if c.isalnum() or c in "-_.=" else "_" for c in config)
    return f"{agent}__{safe}__n{'all' if size is None else size}__d{data_seed}__s{seed}"


def _apply_overrides(settings: dict, overrides: dict) -> dict:
    out = json.loads(json.dumps(settings))  # a deep copy of plain data
    for dotted, value in overrides.items():
        target = out
        parts = dotted.split(".")
        for part in parts[:-1]:
            target = target.setdefault(part, {})
        target[parts[-1]] = value
    return out


def _fail(source: str, key: str, message: str) -> SpecError:
    return SpecError(f"{source}: '{key}' {message}")


def _int_list(source: str, key: str, value: Any, minimum: int = 0) -> list[int]:
    """A list of distinct integers >= ``minimum`` (one integer is a list of one); a value given twice would name two
    trials alike."""
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, int) and not isinstance(v, bool) and v >= minimum for v in values):
        raise _fail(source, key, f"must be an integer or a list of integers, each >= {minimum}, got {value!r}")
    twice = sorted(v for v, n in collections.Counter(values).items() if n > 1)
    if twice:
        raise _fail(source, key, f"lists {', '.join(map(str, twice))} more than once; give each value once")
    return values


def _number(source: str, key: str, value: Any) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise _fail(source, key, f"must be a number, got {value!r}")
    return float(value)


def _positive_int(source: str, key: str, value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise _fail(source, key, f"must be a positive integer, got {value!r}")
    return value


def _env_spec(env_id: str) -> Any:
    """gymnasium's registered spec of ``env_id``; a ``module:Env-v0`` id imports its module first, as
    ``gymnasium.make`` does (the module registers the env when imported)."""
    import importlib

    import gymnasium as gym

    module, _, name = env_id.rpartition(":")
    if module:
        importlib.import_module(module)
    return gym.spec(name)


def registered_threshold(env_id: str) -> float | None:
    """The return at which gymnasium counts ``env_id`` solved (its spec's ``reward_threshold``), or ``None``."""
    import gymnasium as gym

    try:
        threshold = _env_spec(env_id).reward_threshold
    except (gym.error.Error, ImportError):
        return None
    return None if threshold is None else float(threshold)


def _check_registered(source: str, env_id: str) -> None:
    """Refuse an ``env`` that gymnasium does not know, before any trial starts (gymnasium's message says what is
    close)."""
    import gymnasium as gym

    try:
        _env_spec(env_id)
    except (gym.error.Error, ImportError) as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise _fail(source, "env", f"is not a registered gymnasium id ({reason}); give an id from gymnasium.registry") from err


def _checked_env_kwargs(source: str, env_id: str, env_kwargs: Any) -> dict:
    """The spec's ``env_kwargs``, checked by making the env with them (an argument it does not take is named)."""
    from sb3_bcqq.common.envs import check_env_kwargs
    from sb3_bcqq.common.spaces import env_spaces

    try:
        kwargs = check_env_kwargs(env_kwargs)
        if kwargs:
            env_spaces(env_id, kwargs)
    except ValueError as err:
        raise _fail(source, "env_kwargs", str(err).removeprefix("env_kwargs").strip()) from err
    return kwargs


def _check_stored_dataset(source: str, env_id: str, env_kwargs: dict, datasets: dict) -> None:
    """Refuse a ``minari`` or ``file`` dataset that is not there, whose spaces are not the env's, or that is smaller
    than a size asked for, before any trial starts. A Minari dataset is opened, not read (its spaces and size are
    metadata)."""
    from sb3_bcqq.common.spaces import env_spaces, spaces_match
    from sb3_bcqq.data.adapters import open_minari
    from sb3_bcqq.data.buffers import buffer_arrays, episode_bounds, n_transitions
    from sb3_bcqq.experiments.datasets import read_file

    key = "datasets.id" if datasets["kind"] == "minari" else "datasets.path"
    try:
        if datasets["kind"] == "file":
            buffer = read_file(datasets["path"], env_id, env_kwargs)
            spaces, rows = (buffer.observation_space, buffer.action_space), n_transitions(buffer)
            episodes = len(episode_bounds(buffer_arrays(buffer)))
        else:
            dataset = open_minari(datasets["id"])
            spaces, rows = (dataset.observation_space, dataset.action_space), int(dataset.total_steps)
            episodes = int(dataset.total_episodes)
    except (ValueError, FileNotFoundError, ImportError, OSError) as err:
        raise _fail(source, key, f"cannot be read: {str(err).strip().splitlines()[0]}") from err
    env = env_spaces(env_id, env_kwargs)
    if not spaces_match(*spaces, *env):
        raise _fail(
            source,
            key,
            f"holds data of the spaces {spaces[0]}, {spaces[1]}, not those of env {env_id} ({env[0]}, {env[1]}); give "
            "the env the data was collected in",
        )
    sizes = datasets.get("size")
    largest = max(sizes) if isinstance(sizes, list) else sizes
    if largest is not None and largest > rows:
        raise _fail(source, "datasets.size", f"asks for {largest} transitions; the dataset holds {rows}")
    if datasets.get("sample") and largest is not None and largest >= rows:
        raise _fail(
            source,
            "datasets.size",
            f"asks for {largest} of the dataset's {rows} transitions: drawn with 'sample', every dataset seed would hold "
            "all of them; give sizes below that, or leave out sample",
        )
    if datasets.get("sample") == "episodes" and episodes == 1:
        raise _fail(
            source, "datasets.sample", "episodes: the dataset holds one episode, the same for every seed; use transitions"
        )


def validate(raw: Any, source: str = "<spec>", base: pathlib.Path | None = None) -> ExperimentSpec:
    """Check a spec's keys and values; raise :class:`SpecError` naming the file and the key."""
    _check_top_level(source, raw)
    env_kwargs = _checked_env_kwargs(source, raw["env"], raw.get("env_kwargs"))
    datasets, all_seeds = _checked_datasets(source, raw["env"], env_kwargs, raw["datasets"], base)
    agents = raw["agents"]
    if not isinstance(agents, dict) or not agents:
        raise _fail(source, "agents", "must map agent names to BCQQ settings")
    arguments = _BCQQArguments.read()
    for name, settings in agents.items():
        _check_agent(source, name, settings, all_seeds, arguments)
    seeds = _int_list(source, "seeds", raw["seeds"])
    steps = _positive_int(source, "steps", raw["steps"])
    evaluation = _checked_evaluation(source, raw.get("evaluation"))
    early = _checked_early_stopping(source, raw["env"], env_kwargs, raw.get("early_stopping"))
    budgets = [steps] + [v["steps"] for v in agents.values() if isinstance(v, dict) and isinstance(v.get("steps"), int)]
    _check_test_seeds(source, evaluation, early, max(budgets))
    search = raw.get("search")
    if search is not None:
        _check_search(source, search, agents, arguments)
    summary = _checked_summary(source, raw["env"], env_kwargs, raw.get("summary"))
    every = _positive_int(source, "checkpoint_every", raw.get("checkpoint_every", 1))
    spec = ExperimentSpec(
        name=raw["name"],
        env=raw["env"],
        datasets=datasets,
        agents={k: dict(v) for k, v in agents.items()},
        seeds=seeds,
        steps=steps,
        evaluation=evaluation,
        early_stopping=early,
        search=search,
        summary=summary,
        checkpoint_every=every,
        env_kwargs=env_kwargs,
        description=str(raw.get("description", "")),
        source=source,
        raw=json.loads(json.dumps(raw)),
    )
    _check_configurations(spec)
    return spec


def _check_top_level(source: str, raw: Any) -> None:
    """The spec is a mapping of known keys with the required ones, a folder-safe ``name`` and a registered ``env``."""
    if not isinstance(raw, dict):
        raise SpecError(f"{source}: a spec is a mapping of keys (name, env, datasets, agents, seeds, steps, ...)")
    unknown = set(raw) - TOP_KEYS
    if unknown:
        raise _fail(source, sorted(unknown)[0], f"is not a spec key; the keys are {sorted(TOP_KEYS)}")
    for key in ("name", "env", "datasets", "agents", "seeds", "steps"):
        if key not in raw:
            raise _fail(source, key, "is required")
    if not isinstance(raw["name"], str) or not _FOLDER_NAME.match(raw["name"]):
        raise _fail(source, "name", f"must be a name without '/' (it names a folder), got {raw['name']!r}")
    if not isinstance(raw["env"], str):
        raise _fail(source, "env", f"must be a gymnasium id, got {raw['env']!r}")
    _check_registered(source, raw["env"])


def _checked_datasets(
    source: str, env_id: str, env_kwargs: dict, given: Any, base: pathlib.Path | None
) -> tuple[dict, list[int]]:
    """The ``datasets`` section with its defaults (``seeds``, a ``noisy_expert``'s ``epsilon``) and a ``file``'s path
    made absolute, and every dataset seed of the spec."""
    _check_dataset_keys(source, given)
    datasets = dict(given)
    datasets["seeds"], all_seeds = _checked_dataset_seeds(source, datasets)
    kind = datasets["kind"]
    if kind == "noisy_expert":
        eps = datasets.setdefault("epsilon", 0.1)
        if not isinstance(eps, (int, float)) or not 0 <= eps <= 1:
            raise _fail(source, "datasets.epsilon", f"must lie in [0, 1], got {eps!r}")
        if env_id != "CartPole-v1":
            raise _fail(source, "datasets.kind", "noisy_expert uses the CartPole expert: env must be CartPole-v1")
    if kind == "minari" and not isinstance(datasets.get("id"), str):
        raise _fail(source, "datasets.id", "must name a Minari dataset (an id or a dataset folder)")
    if kind == "file":
        datasets["path"] = _checked_dataset_path(source, datasets.get("path"), base)
    if kind in ("minari", "file"):
        if len(all_seeds) > 1 and "sample" not in datasets:
            raise _fail(
                source,
                "datasets.seeds",
                f"names {len(all_seeds)} datasets of one {kind} dataset, and without 'sample' every one would read the same "
                "first transitions; set sample: episodes or sample: transitions (each dataset seed draws its own), or "
                "give one seed",
            )
        _check_stored_dataset(source, env_id, env_kwargs, datasets)
    return datasets, all_seeds


def _check_dataset_keys(source: str, given: Any) -> None:
    """``datasets`` is a mapping with a known ``kind``, the keys of that kind, and ``size`` where it is needed."""
    if not isinstance(given, dict):
        raise _fail(source, "datasets", "must be a mapping with a 'kind'")
    kind = given.get("kind")
    if kind not in DATASET_KINDS:
        raise _fail(source, "datasets.kind", f"must be one of {DATASET_KINDS}, got {kind!r}")
    allowed = {"kind", "size", "seeds", *_KIND_KEYS}
    if set(given) - allowed:
        raise _fail(source, f"datasets.{sorted(set(given) - allowed)[0]}", f"is not a dataset key ({sorted(allowed)})")
    for key, owners in _KIND_KEYS.items():
        if key in given and kind not in owners:
            kinds = " and ".join(map(repr, owners))
            raise _fail(source, f"datasets.{key}", f"applies to kind {kinds} only, not {kind!r}; leave it out")
    if "sample" in given:
        from sb3_bcqq.data.subsets import SAMPLE_UNITS

        if given["sample"] not in SAMPLE_UNITS:
            raise _fail(source, "datasets.sample", f"must be one of {SAMPLE_UNITS}, got {given['sample']!r}")
        if "size" not in given:
            raise _fail(source, "datasets.size", "is required with 'sample' (the transitions each dataset seed draws)")
    if "size" in given:
        _int_list(source, "datasets.size", given["size"], minimum=1)
    elif kind in ("random", "noisy_expert"):
        raise _fail(source, "datasets.size", f"is required for kind {kind!r}")


def _checked_dataset_path(source: str, path: Any, base: pathlib.Path | None) -> str:
    """A ``file`` dataset's path, made absolute (relative paths are the spec's: the trials run in other working
    directories)."""
    if not isinstance(path, str):
        raise _fail(source, "datasets.path", "must be the path of a dataset file (.npz, .pkl or .h5)")
    resolved = pathlib.Path(path)
    if not resolved.is_absolute() and base is not None:
        resolved = base / resolved
    if not resolved.exists():
        raise _fail(source, "datasets.path", f"names {resolved}, which does not exist")
    return str(resolved.resolve())


def _checked_dataset_seeds(source: str, datasets: dict) -> tuple[list[int] | dict[int, list[int]], list[int]]:
    """``datasets.seeds`` (default ``[0]``; a mapping needs one list per size) and all of its seeds, sorted."""
    given = datasets.get("seeds", [0])
    if not isinstance(given, dict):
        seeds = _int_list(source, "datasets.seeds", given)
        return seeds, seeds
    size = datasets.get("size")
    sizes: list = size if isinstance(size, list) else [size]
    if set(given) != set(sizes):
        raise _fail(source, "datasets.seeds", f"as a mapping needs one entry per size {sizes}, got {sorted(given)}")
    per_size = {int(k): _int_list(source, f"datasets.seeds.{k}", v) for k, v in given.items()}
    return per_size, sorted({s for v in per_size.values() for s in v})


@dataclass(frozen=True)
class _BCQQArguments:
    """The names an agent or a search point is checked against: ``names``, the keyword arguments of :class:`BCQQ`
    (of which the env's and the runner's are refused apart); ``policy_options``, the policy's (refused with a pointer
    to ``policy_kwargs``); ``numeric``, those whose defaults are numbers (a quoted number is refused)."""

    names: set[str]
    policy_options: set[str]
    numeric: set[str]

    @classmethod
    def read(cls) -> _BCQQArguments:
        from sb3_bcqq.bcqq.bcqq import BCQQ
        from sb3_bcqq.bcqq.policies import BCQQPolicy

        defaults = BCQQ.arguments()
        return cls(
            names=set(defaults) - {"env", "replay_buffer", "_init_setup_model"},
            policy_options=BCQQPolicy.option_names(),
            numeric={k for k, v in defaults.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
        )

    def check_value(self, source: str, key: str, argument: str, value: Any) -> None:
        """Refuse a string where ``argument`` takes a number (e.g. a quoted ``"0.001"``, which BCQQ would get as
        text), unless it is rl-zoo's schedule ``lin_X`` of an argument that takes one."""
        from sb3_bcqq.common.schedules import SCHEDULED, is_schedule_text

        if argument in SCHEDULED and is_schedule_text(value):  # read by with_schedules
            return
        if argument in self.numeric and isinstance(value, str):
            raise _fail(source, key, f"must be a number, got the string {value!r}")


def _check_agent(source: str, name: Any, settings: Any, all_seeds: list[int], arguments: _BCQQArguments) -> None:
    """One entry of ``agents``: a folder-safe name, a policy, and BCQQ keyword arguments (plus its own
    ``dataset_seeds`` and ``steps``)."""
    if not isinstance(name, str) or not _FOLDER_NAME.match(name):
        raise _fail(source, f"agents.{name}", "must be named without '/' (its name is part of its trials' folders)")
    if not isinstance(settings, dict) or "policy" not in settings:
        raise _fail(source, f"agents.{name}", "must be a mapping with a 'policy' (MlpPolicy or VQCPolicy)")
    if not isinstance(settings.get("policy_kwargs", {}), dict):
        raise _fail(source, f"agents.{name}.policy_kwargs", f"must be a mapping, got {settings['policy_kwargs']!r}")
    if settings["policy"] not in _POLICIES:
        raise _fail(source, f"agents.{name}.policy", f"must be MlpPolicy or VQCPolicy, got {settings['policy']!r}")
    for key in settings:
        if key in _ENV_ARGUMENTS:
            raise _fail(source, f"agents.{name}.{key}", "is the spec's, for every agent: set env (and env_kwargs) at the top")
        if key in arguments.policy_options and key not in arguments.names:
            raise _fail(source, f"agents.{name}.{key}", "is a policy option: put it under policy_kwargs")
        if key not in arguments.names | {"dataset_seeds", "steps"}:
            raise _fail(source, f"agents.{name}.{key}", f"is not a BCQQ argument ({sorted(arguments.names)})")
        arguments.check_value(source, f"agents.{name}.{key}", key, settings[key])
    if "dataset_seeds" in settings:
        seeds = _int_list(source, f"agents.{name}.dataset_seeds", settings["dataset_seeds"])
        if set(seeds) - set(all_seeds):
            raise _fail(source, f"agents.{name}.dataset_seeds", f"must be among datasets.seeds {all_seeds}")
    if "steps" in settings:
        _positive_int(source, f"agents.{name}.steps", settings["steps"])
    for key in _RUNNER_KEYS:
        if key in settings:
            raise _fail(source, f"agents.{name}.{key}", "is set by the runner, not the spec")


def _checked_evaluation(source: str, given: Any) -> dict:
    """The ``evaluation`` section over its defaults (``test`` only where it is given)."""
    evaluation: dict[str, Any] = dict(every=1000, episodes=10, seed=1000)
    given = given or {}
    if not isinstance(given, dict) or set(given) - {*evaluation, "test"}:
        raise _fail(source, "evaluation", f"takes the keys {sorted([*evaluation, 'test'])}, got {given!r}")
    evaluation.update(given)
    for key in ("every", "episodes"):
        _positive_int(source, f"evaluation.{key}", evaluation[key])
    _reset_seed(source, "evaluation.seed", evaluation["seed"])
    if "test" in given:
        test = given["test"]
        if not isinstance(test, dict) or set(test) != {"episodes", "seed"}:
            example = "{episodes: 100, seed: 2000}"
            raise _fail(source, "evaluation.test", f"takes the keys episodes and seed (e.g. {example}), got {test!r}")
        _positive_int(source, "evaluation.test.episodes", test["episodes"])
        _reset_seed(source, "evaluation.test.seed", test["seed"])
        evaluation["test"] = dict(episodes=test["episodes"], seed=test["seed"])
    return evaluation


def _reset_seed(source: str, key: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise _fail(source, key, f"must be an integer >= 0 (a reset seed), got {value!r}")


def _check_test_seeds(source: str, evaluation: dict, early: dict | None, steps: int) -> None:
    """The held-out test's reset seeds overlap neither the evaluations' nor the authors' early-stopping episodes'."""
    test = evaluation.get("test")
    if test is None:
        return
    seeds = range(test["seed"], test["seed"] + test["episodes"])
    used = [("the evaluations'", range(evaluation["seed"], evaluation["seed"] + evaluation["episodes"]))]
    if early is not None and early["rule"] == "authors":
        used.append(("the authors' early stopping's", range(AUTHORS_SEED, AUTHORS_SEED + steps // early["every"])))
    for whose, other in used:
        if seeds.start < other.stop and other.start < seeds.stop:
            raise _fail(
                source,
                "evaluation.test.seed",
                f"its reset seeds {seeds.start}-{seeds.stop - 1} overlap {whose} ({other.start}-{other.stop - 1}): a "
                "held-out test needs episodes that nothing else sees; choose a seed outside that range",
            )


def _checked_early_stopping(source: str, env_id: str, env_kwargs: dict, early: Any) -> dict | None:
    """The ``early_stopping`` section over its defaults, or ``None`` without one."""
    if early is None:
        return None
    if not isinstance(early, dict) or early.get("rule") not in EARLY_STOPPING_RULES:
        raise _fail(source, "early_stopping.rule", f"must be one of {EARLY_STOPPING_RULES}")
    if set(early) - {"rule", "threshold", "every"}:
        raise _fail(source, "early_stopping", "takes the keys rule, threshold, every")
    if "every" in early and early["rule"] != "authors":
        raise _fail(
            source,
            "early_stopping.every",
            "applies to the rule 'authors' only (its own one-episode checks); the rule 'paper' stops at the "
            "evaluations, every evaluation.every steps",
        )
    if "threshold" not in early and (env_id != "CartPole-v1" or env_kwargs):
        made = f"env {env_id}" + (f" with env_kwargs {env_kwargs}" if env_kwargs else "")
        raise _fail(
            source,
            "early_stopping.threshold",
            f"is needed for {made}: the default, 500, is the registered CartPole-v1's largest return",
        )
    early = dict(dict(threshold=500.0, every=50), **early)
    _positive_int(source, "early_stopping.every", early["every"])
    _number(source, "early_stopping.threshold", early["threshold"])
    return early


def _check_search(source: str, search: Any, agents: dict, arguments: _BCQQArguments) -> None:
    """The ``search`` section: a grid of agent keyword arguments (dotted keys) to lists of distinct values, and the
    agents it applies to."""
    if not isinstance(search, dict) or not isinstance(search.get("grid"), dict) or not search["grid"]:
        raise _fail(source, "search.grid", "must map agent settings (dotted keys) to lists of values")
    for dotted, values in search["grid"].items():
        key, argument = f"search.grid.{dotted}", dotted.split(".")[0]
        if not isinstance(values, list) or not values:
            raise _fail(source, key, "must be a non-empty list of values")
        twice = [v for i, v in enumerate(values) if v in values[:i]]
        if twice:
            raise _fail(source, key, f"lists {twice[0]!r} more than once; give each value once")
        if argument in arguments.policy_options - arguments.names:
            raise _fail(source, key, f"is a policy option: write policy_kwargs.{dotted}")
        if argument not in arguments.names:
            raise _fail(source, key, f"is not a BCQQ argument ({sorted(arguments.names)})")
        if argument in _ENV_ARGUMENTS:
            raise _fail(source, key, "is the spec's env, the same for every trial: one env per spec")
        if dotted in _RUNNER_KEYS:
            raise _fail(source, key, "is set by the runner, not the spec (training seeds: seeds)")
        for value in values:
            arguments.check_value(source, key, dotted, value)
            if dotted == "policy" and value not in _POLICIES:
                raise _fail(source, "search.grid.policy", f"must list MlpPolicy or VQCPolicy, got {value!r}")
    names = search.get("agents", list(agents))
    if not isinstance(names, list) or set(names) - set(agents):
        raise _fail(source, "search.agents", f"must list agents of the spec ({sorted(agents)})")


def _checked_summary(source: str, env_id: str, env_kwargs: dict, given: Any) -> dict:
    """The ``summary`` section over its defaults (the env's registered ``reward_threshold``, which a spec with
    ``env_kwargs`` or an env that registers none must replace)."""
    summary = dict(threshold=registered_threshold(env_id), bootstrap=2000)
    given = given or {}
    if not isinstance(given, dict) or set(given) - set(summary):
        raise _fail(source, "summary", f"takes the keys {sorted(summary)}")
    summary.update(given)
    if env_kwargs and "threshold" not in given:
        raise _fail(
            source,
            "summary.threshold",
            f"is needed with env_kwargs {env_kwargs}: the env's registered reward_threshold is for the env as registered; "
            "give the return its runs are counted solved at, e.g. summary: {threshold: 1.0}",
        )
    if summary["threshold"] is None:
        raise _fail(
            source,
            "summary.threshold",
            f"is needed: env {env_id} registers no reward_threshold, the return its runs are counted solved at; "
            "give one, e.g. summary: {threshold: 1.0}",
        )
    _number(source, "summary.threshold", summary["threshold"])
    _positive_int(source, "summary.bootstrap", summary["bootstrap"])
    return summary


def _check_configurations(spec: ExperimentSpec) -> None:
    """Build every configuration once (its BCQQ arguments checked, its policy made on the env's spaces), so that what
    only building tells fails on load, naming the agent (and the search point), before any trial starts."""
    from sb3_bcqq.bcqq.bcqq import BCQQ
    from sb3_bcqq.bcqq.policies import BCQQPolicy
    from sb3_bcqq.common.classes import with_classes
    from sb3_bcqq.common.schedules import with_schedules
    from sb3_bcqq.common.spaces import env_spaces

    checked = set()
    observation_space, action_space = env_spaces(spec.env, spec.env_kwargs)
    for trial in spec.trials():  # names unique; every configuration's BCQQ arguments and policy built once
        if (trial.agent, trial.config) not in checked:
            checked.add((trial.agent, trial.config))
            arguments = {k: v for k, v in trial.kwargs.items() if k not in ("policy", "policy_kwargs")}
            where = f"agents.{trial.agent}" + ("" if trial.config == "default" else f" (search point {trial.config})")
            try:
                BCQQ.check_arguments(**with_schedules(arguments))
                policy = cast(type[BCQQPolicy], BCQQ.policy_aliases[trial.kwargs["policy"]])
                options = with_classes(trial.kwargs.get("policy_kwargs", {}))
                policy.check_options(**options)
                unused = policy.unused_options(**options)
                if unused:
                    raise ValueError(f"{unused}; leave it out")
                # what only building tells (a circuit's size and layers, an angle scaling's name): the networks on the
                # env's spaces, without their optimizer (check_options checked its arguments' names; making one
                # imports torch._dynamo, which takes seconds)
                policy(observation_space, action_space, lambda _: 1e-3, **{**options, **_unbuilt_optimizer()})
            except (ValueError, TypeError) as err:
                raise _fail(spec.source, where, str(err)) from err


def _unbuilt_optimizer() -> dict[str, Any]:
    import torch as th

    class Unbuilt(th.optim.Optimizer):
        """Stands in for a policy's optimizer where its networks are built only to be checked: it skips torch's
        ``Optimizer.__init__``."""

        def __init__(self, params: Any, **kwargs: Any) -> None:
            pass

    return dict(optimizer_class=Unbuilt, optimizer_kwargs={})


def resolve(path_or_name: str | pathlib.Path) -> pathlib.Path:
    """A spec file: a path, or the name of a shipped spec (``sb3_bcqq/experiments/specs/<name>.yml``)."""
    path = pathlib.Path(path_or_name)
    if path.exists():
        return path
    shipped = SPECS_DIR / f"{path_or_name}.yml"
    if shipped.exists():
        return shipped
    names = sorted(p.stem for p in SPECS_DIR.glob("*.yml"))
    raise SpecError(f"No spec at {path_or_name}; give a YAML file or one of the shipped specs: {', '.join(names)}")


def load_spec(path_or_name: str | pathlib.Path) -> ExperimentSpec:
    """Read and validate a spec file (or a shipped spec by name)."""
    path = resolve(path_or_name)
    try:
        raw = load_yaml(path.read_text())
    except yaml.YAMLError as err:
        raise SpecError(f"{path}: not valid YAML ({err})") from err
    return validate(raw, str(path), path.parent)


def shipped_specs() -> list[str]:
    """The names of the specs that come with the package."""
    return sorted(p.stem for p in SPECS_DIR.glob("*.yml"))
