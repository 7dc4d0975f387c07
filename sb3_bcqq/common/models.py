"""Saved SB3 models: which algorithm wrote a ``.zip``, and loading any SB3 or sb3-contrib model by it."""

from __future__ import annotations

import importlib
import io
import json
import pathlib
import zipfile
from typing import Any

# algorithm name -> (module, class); the sb3-contrib ones need that package
ALGORITHMS: dict[str, tuple[str, str]] = {
    "a2c": ("stable_baselines3", "A2C"),
    "ddpg": ("stable_baselines3", "DDPG"),
    "dqn": ("stable_baselines3", "DQN"),
    "ppo": ("stable_baselines3", "PPO"),
    "sac": ("stable_baselines3", "SAC"),
    "td3": ("stable_baselines3", "TD3"),
    "ars": ("sb3_contrib", "ARS"),
    "crossq": ("sb3_contrib", "CrossQ"),
    "ppo_mask": ("sb3_contrib", "MaskablePPO"),
    "ppo_recurrent": ("sb3_contrib", "RecurrentPPO"),
    "qrdqn": ("sb3_contrib", "QRDQN"),
    "tqc": ("sb3_contrib", "TQC"),
    "trpo": ("sb3_contrib", "TRPO"),
    "bcqq": ("sb3_bcqq", "BCQQ"),
}
# the policy modules of sb3-bcqq 0.1, and where their classes live now
LEGACY_POLICY_MODULES = {"sb3_bcqq.policies": "sb3_bcqq.bcqq.policies"}


def saved_data(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 ``.zip`` (the class attributes; pickled objects stay serialised). A file object is
    rewound afterwards."""
    if isinstance(path, (str, pathlib.Path)):
        p = pathlib.Path(path)
        if not p.exists() and p.with_suffix(".zip").exists():
            p = p.with_suffix(".zip")
        if not p.exists():
            raise FileNotFoundError(f"No saved model at {path}")
        source: Any = p
    else:
        source = path
    start = source.tell() if hasattr(source, "tell") else None
    try:
        with zipfile.ZipFile(source) as archive:
            if "data" not in archive.namelist():
                raise ValueError(f"{path} is not an SB3 model: the zip has no 'data' entry")
            return json.loads(archive.read("data").decode())
    except zipfile.BadZipFile as err:
        raise ValueError(f"{path} is not an SB3 model .zip ({err})") from err
    finally:
        if start is not None:
            source.seek(start)


def policy_module(data: dict[str, Any]) -> str:
    """The module of the saved policy class."""
    policy = data.get("policy_class", {})
    return str(policy.get("__module__", "")) if isinstance(policy, dict) else ""


def algorithm_of(path: str | pathlib.Path | io.BufferedIOBase) -> str:
    """The algorithm that saved a model ``.zip`` (a key of :data:`ALGORITHMS`), read from its policy class and, for
    the actor-critic policies that PPO, A2C and TRPO share, from their settings."""
    data = saved_data(path)
    module = LEGACY_POLICY_MODULES.get(policy_module(data), policy_module(data))
    parts = module.split(".")
    if parts[0] == "sb3_bcqq":
        return "bcqq"
    if len(parts) >= 3 and parts[0] in ("stable_baselines3", "sb3_contrib") and parts[1] != "common":
        if parts[1] in ALGORITHMS:
            return parts[1]
    if module == "stable_baselines3.common.policies" or parts[:2] == ["stable_baselines3", "common"]:
        if "cg_max_steps" in data:
            return "trpo"
        if "clip_range" in data:
            return "ppo"
        if "use_rms_prop" in data or "rms_prop_eps" in data:
            return "a2c"
    raise ValueError(
        f"Cannot tell which algorithm saved {path} (policy class from {module or 'an unknown module'}); name it, "
        f"e.g. --algo dqn (one of {sorted(ALGORITHMS)})"
    )


def algorithm_class(name: str) -> Any:
    """The class of an algorithm name of :data:`ALGORITHMS`."""
    key = name.lower().replace("-", "_")
    if key not in ALGORITHMS:
        raise ValueError(f"Unknown algorithm {name!r}; use one of {sorted(ALGORITHMS)}")
    module, cls = ALGORITHMS[key]
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as err:
        raise ImportError(f"{cls} comes with the {module} package: pip install {module.replace('_', '-')}") from err


def load_model(path: str | pathlib.Path, algo: str | None = None, **kwargs: Any) -> Any:
    """Load an SB3, sb3-contrib or BCQQ model ``.zip``; the algorithm is read from the file unless ``algo`` names it
    (an ``algo`` other than the one the file shows is refused: the other class cannot load it)."""
    if algo is None:
        return algorithm_class(algorithm_of(path)).load(path, **kwargs)
    cls = algorithm_class(algo)
    try:
        found = algorithm_of(path)
    except ValueError:  # the file does not tell: take the name given
        found = None
    if found is not None and algorithm_class(found) is not cls:
        raise ValueError(
            f"{path} holds a {algorithm_class(found).__name__} model, not a {cls.__name__} one; leave out the algorithm "
            "(it is read from the file)"
        )
    return cls.load(path, **kwargs)
