"""Command line, after rl-baselines3-zoo's conventions: ``sb3-bcqq {collect,train,evaluate,demo,experiment}`` (also
``python -m sb3_bcqq``). ``--help`` on each command lists its options. A bad value ends in one line on stderr and
exit status 2, never a traceback."""

from __future__ import annotations

import argparse
import ast
import os
import pathlib
import sys
import time
from dataclasses import dataclass, replace
from typing import Any, NoReturn

import numpy as np
import torch as th
from gymnasium import error as gym_error

from sb3_bcqq.common.classes import ACTIVATIONS, OPTIMIZERS, class_named, with_classes
from sb3_bcqq.common.schedules import with_schedules

PROG = "sb3-bcqq"


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): ``sb3-bcqq train: error: ...``."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ------------------------------------------------------------------------------------------------ values
def _expression(node: ast.AST) -> Any:
    """The value of a settings expression as rl-zoo writes them (``dict(net_arch=[64, 64], activation_fn=nn.ReLU)``):
    literals, lists, tuples, mappings, ``dict(...)`` with keywords, and activation and optimizer classes by name;
    nothing is executed."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        if any(k.arg is None for k in node.keywords):
            raise ValueError("dict(**...) is not read")
        return {k.arg: _expression(k.value) for k in node.keywords}
    if isinstance(node, (ast.List, ast.Tuple)):
        values = [_expression(e) for e in node.elts]
        return values if isinstance(node, ast.List) else tuple(values)
    if isinstance(node, ast.Dict):
        if any(k is None for k in node.keys):
            raise ValueError("{**...} is not read")
        return {_expression(k): _expression(v) for k, v in zip(node.keys, node.values, strict=True) if k is not None}
    if isinstance(node, (ast.Name, ast.Attribute)):
        cls = class_named(ast.unparse(node))
        if cls is None:
            raise ValueError(f"{ast.unparse(node)} is not an activation or optimizer class known here")
        return cls
    return ast.literal_eval(node)


def _read_expression(text: str) -> Any:
    """The value of a settings expression in ``text`` (:func:`_expression`)."""
    return _expression(ast.parse(text.strip(), mode="eval").body)


def parse_value(text: str) -> Any:
    """A hyperparameter value: a Python literal (``0.95``, ``[64, 64]``, ``{'net_arch': [8]}``, ``True``), rl-zoo's
    ``dict(...)`` form (:func:`_expression`), the name of an activation (``Tanh``) or optimizer (``SGD``) class, or
    else the text itself (``huber``)."""
    cls = class_named(text)
    if cls is not None:
        return cls
    try:
        return _read_expression(text)
    except (ValueError, SyntaxError, TypeError):
        return text


def _named_classes(value: Any) -> Any:
    """Activation and optimizer names (from YAML) as classes, inside nested settings; a ``policy_kwargs`` written as
    rl-zoo writes it, as a string (``"dict(net_arch=[64, 64])"``), read as its mapping."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if k == "policy_kwargs" and isinstance(v, str):
                try:
                    v = _read_expression(v)
                    if not isinstance(v, dict):
                        raise ValueError("not a mapping")
                except (ValueError, SyntaxError, TypeError) as err:
                    raise CliError(
                        f"policy_kwargs {value[k]!r} cannot be read ({err}): write a YAML mapping, or dict(...) of "
                        f"literals and activation ({', '.join(ACTIVATIONS)}) or optimizer ({', '.join(OPTIMIZERS)}) classes"
                    ) from err
            out[k] = v if k in ("activation_fn", "optimizer_class") else _named_classes(v)
        try:
            return with_classes(out)
        except ValueError as err:
            raise CliError(str(err)) from err
    return value


def merge_setting(settings: dict, key: str, value: Any) -> None:
    """Set ``key`` in ``settings``; a dotted key (``policy_kwargs.net_arch``) sets a nested entry."""
    parts = key.split(".")
    target = settings
    for part in parts[:-1]:
        child = target.setdefault(part, {})
        if not isinstance(child, dict):
            raise CliError(f"{key}: {part} is {child!r}, not a mapping")
        target = child
    if isinstance(value, dict) and isinstance(target.get(parts[-1]), dict):
        target[parts[-1]] = {**target[parts[-1]], **value}
    else:
        target[parts[-1]] = value


def parse_hyperparams(items: list[str]) -> dict:
    """``KEY:VALUE`` pairs (rl-zoo's ``--hyperparams``) -> settings."""
    settings: dict = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise CliError(f"--hyperparams takes KEY:VALUE pairs such as batch_size:64, got {item!r}")
        merge_setting(settings, key.strip(), parse_value(value.strip()))
    return _named_classes(settings)


def parse_env_kwargs(items: list[str] | None) -> dict | None:
    """``KEY:VALUE`` pairs (rl-zoo's ``--env-kwargs``) -> the env's keyword arguments, each value a Python literal or
    else the text itself; ``None`` where the option is not given, ``{}`` for the option alone."""
    if items is None:
        return None
    kwargs: dict = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key.strip().isidentifier():
            raise CliError(f"--env-kwargs takes KEY:VALUE pairs such as sutton_barto_reward:True, got {item!r}")
        try:
            kwargs[key.strip()] = _read_expression(value)
        except (ValueError, SyntaxError, TypeError):
            kwargs[key.strip()] = value.strip()
    return kwargs


def over_env_kwargs(items: list[str] | None, base: dict) -> dict | None:
    """--env-kwargs over the keyword arguments ``base`` (the data's, the model's), as rl-zoo's ``enjoy`` updates those
    of a run's ``args.yml``: the pairs given replace theirs, the rest stay; the option alone asks for the registered
    env (``{}``); ``None`` where it is not given."""
    given = parse_env_kwargs(items)
    if not given:
        return given
    return {**base, **given}


def _with_kwargs(env_id: str, env_kwargs: dict) -> str:
    """``env_id`` with its keyword arguments, for messages."""
    return env_id + (f" {env_kwargs}" if env_kwargs else "")


def _read_yaml(path: pathlib.Path, problem: str) -> Any:
    """The YAML document in ``path`` (:func:`~sb3_bcqq.common.yaml_files.load_yaml`); where it is not YAML, a one-line
    error: ``problem`` with ``{error}`` replaced by the first line of YAML's."""
    from sb3_bcqq.common.imports import require
    from sb3_bcqq.common.yaml_files import load_yaml

    yaml = require("yaml", "pip install pyyaml (or: pip install 'sb3-bcqq[experiments]')")
    try:
        return load_yaml(path.read_text())
    except yaml.YAMLError as err:
        raise CliError(problem.format(error=str(err).splitlines()[0])) from err


def load_conf_file(path: str, env_id: str | None) -> dict:
    """A YAML file of settings: a mapping of BCQQ arguments, or rl-zoo's layout (env id -> settings)."""
    p = pathlib.Path(path)
    if not p.exists():
        raise CliError(f"--conf-file {path}: no such file")
    data = _read_yaml(p, f"--conf-file {path}: not valid YAML ({{error}})") or {}
    if not isinstance(data, dict):
        raise CliError(f"--conf-file {path}: expected a mapping of settings")
    if env_id is not None and isinstance(data.get(env_id), dict):
        data = data[env_id]
    return _named_classes(data)


# ------------------------------------------------------------------------------------------------ data
def output_file(path: pathlib.Path, overwrite: bool) -> pathlib.Path:
    """``path``, checked before any work starts: a file the command may write; an existing one only with
    ``--overwrite``, so that nothing saved earlier is replaced by accident."""
    if path.is_dir():
        raise CliError(f"--out {path} is a folder; name a file in it, e.g. --out {path / 'name'}")
    if path.exists() and not overwrite:
        raise CliError(f"{path} exists; pass --overwrite to replace it, or choose another --out")
    return path


def output_folder(path: pathlib.Path, overwrite: bool) -> pathlib.Path:
    """A folder the command writes files into: one that holds files already only with ``--overwrite``."""
    if path.is_file() or (path.is_dir() and any(path.iterdir()) and not overwrite):
        raise CliError(f"{path} holds earlier output; pass --overwrite to write into it, or choose another --out")
    return path


def model_file(out: str, overwrite: bool) -> pathlib.Path:
    """The ``.zip`` a model is saved to for ``--out``: SB3 appends ``.zip`` to a name without a suffix, and saves a
    name with another suffix as it is, so any other suffix is refused (it would write a zip over, say, a dataset)."""
    path = pathlib.Path(out)
    if path.suffix == "":
        path = pathlib.Path(f"{path}.zip")
    elif path.suffix != ".zip":
        raise CliError(f"--out {out}: a model is saved as a .zip file; use --out {out}.zip or a name ending in .zip")
    return output_file(path, overwrite)


def load_data(source: str, n_actions: int | None = None):
    """A dataset: ``.npz`` (our format), ``.pkl`` (an SB3 ``ReplayBuffer``), ``.h5`` (a d3rlpy dump), ``minari:ID`` or
    a Minari dataset folder."""
    from sb3_bcqq.data import from_minari
    from sb3_bcqq.data.adapters import DATA_FILES, load_file

    if source.startswith("minari:"):
        dataset_id = source.removeprefix("minari:")
        try:
            return from_minari(dataset_id)
        except FileNotFoundError as err:  # Minari's message offers load_dataset's download=True
            where = str(err).split(". ")[0]  # without Minari's advice to pass download=True, an API argument
            raise CliError(f"{where}: download it first (`minari download {dataset_id}`) or give its folder") from err
    p = pathlib.Path(source)
    if not p.exists():
        raise CliError(f"no dataset at {p}; make one with `{PROG} collect --out {p}`")
    if p.is_dir():
        return from_minari(p)
    if p.suffix not in DATA_FILES:
        raise CliError(f"{p}: unknown dataset format {p.suffix!r}; use .npz, .pkl, .h5 (d3rlpy) or minari:ID")
    return load_file(p, n_actions=n_actions)


def _behaviour(name: str, algo: str | None, env_id: str):
    if name == "random":
        return "random"
    if name == "expert":
        if env_id != "CartPole-v1":
            raise CliError("the built-in expert is for CartPole-v1; use --policy random or a saved SB3 model .zip")
        from sb3_bcqq.data import CartPoleExpert

        return CartPoleExpert()
    if not pathlib.Path(name).exists() and not pathlib.Path(name + ".zip").exists():
        raise CliError(f"--policy must be 'random', 'expert' or a saved SB3 model .zip; no file {name!r}")
    from sb3_bcqq.common.models import load_model

    return load_model(name, algo=algo, device="cpu")


def _vec_normalize_file(given: str | None, policy: str, env_id: str) -> pathlib.Path | None:
    """The observation statistics of ``collect``'s policy: ``--vecnormalize FILE``, none for ``none``, and by default
    rl-zoo's ``<the model's folder>/<env id>/vecnormalize.pkl`` where that file exists (as rl-zoo's enjoy loads it)."""
    model = policy not in ("random", "expert")
    if given is not None and given.lower() == "none":
        return None
    if given is not None:
        if not model:
            raise CliError(f"--vecnormalize normalises what a saved model sees; --policy {policy} sees none: leave it out")
        if not pathlib.Path(given).is_file():
            raise CliError(f"--vecnormalize: no file {given!r} (VecNormalize.save's file, e.g. rl-zoo's vecnormalize.pkl)")
        return pathlib.Path(given)
    return _zoo_file(policy, env_id, "vecnormalize.pkl")


def _zoo_file(policy: str, env_id: str, name: str) -> pathlib.Path | None:
    """rl-zoo's ``<the model's folder>/<env id>/NAME`` beside a saved model ``policy``, where that file exists."""
    path = pathlib.Path(policy).parent / env_id / name
    return path if policy not in ("random", "expert") and path.is_file() else None


def _zoo_env_kwargs(policy: str, env_id: str) -> tuple[dict, pathlib.Path | None]:
    """The env keyword arguments an rl-zoo run trained a saved model with: ``env_kwargs`` of ``<the model's
    folder>/<env id>/args.yml`` where that file exists (as rl-zoo's enjoy reads them), with the file; else none."""
    path = _zoo_file(policy, env_id, "args.yml")
    if path is None:
        return {}, None
    from sb3_bcqq.common.envs import check_env_kwargs

    saved = _read_yaml(path, f"{path}: not the args.yml rl-zoo saves ({{error}}); move it away or pass --env-kwargs")
    kwargs = saved.get("env_kwargs") if isinstance(saved, dict) else None
    if not kwargs:
        return {}, path
    try:
        return check_env_kwargs(kwargs, f"{path}'s env_kwargs"), path
    except ValueError as err:
        raise CliError(str(err)) from err


def _policy_env_kwargs(items: list[str] | None, policy: str, env_id: str) -> dict:
    """The env keyword arguments to run a saved policy in: its rl-zoo run's (:func:`_zoo_env_kwargs`, said when used),
    updated by --env-kwargs."""
    saved, path = _zoo_env_kwargs(policy, env_id)
    env_kwargs = over_env_kwargs(items, saved)
    if env_kwargs is None:
        env_kwargs = saved
    if saved:
        print(f"the policy's rl-zoo run made {env_id} with {saved} ({path}): using {env_kwargs or 'the registered env'}")
    return env_kwargs


def cmd_collect(args: argparse.Namespace) -> None:
    from sb3_bcqq.common.envs import make_env
    from sb3_bcqq.common.spaces import observations_match
    from sb3_bcqq.data import collect_transitions, save_npz, to_minari
    from sb3_bcqq.data.adapters import check_new_minari_id, npz_path

    if args.n < 1:
        raise CliError(f"--n must be >= 1 transitions, got {args.n}")
    out = args.out
    if out.startswith("minari:"):  # checked before collecting; Minari does not replace a dataset, so no --overwrite
        check_new_minari_id(out.removeprefix("minari:"))
    else:
        suffix = pathlib.Path(out).suffix
        if suffix not in ("", ".npz", ".pkl"):  # numpy would write OUT.npz, a name that train --data refuses
            raise CliError(
                f"--out {out}: collect writes FILE.npz, FILE.pkl (an SB3 ReplayBuffer) or minari:NAMESPACE/NAME-vN, "
                f"not {suffix!r} files"
            )
        output_file(pathlib.Path(out) if suffix == ".pkl" else npz_path(out), args.overwrite)
    env_kwargs = _policy_env_kwargs(args.env_kwargs, args.policy, args.env)
    env = make_env(args.env, env_kwargs)
    policy = _behaviour(args.policy, args.algo, args.env)
    if hasattr(policy, "observation_space") and not observations_match(policy.observation_space, env.observation_space):
        raise CliError(
            f"the model acts on observations of {policy.observation_space}, {args.env} has {env.observation_space}: "
            "collect in the env it was trained on"
        )
    vec_normalize = _vec_normalize_file(args.vecnormalize, args.policy, args.env)
    if vec_normalize is not None:
        print(f"the policy sees observations normalised with {vec_normalize} (the data keeps the env's own)")
    buffer = collect_transitions(env, args.n, policy, args.epsilon, args.seed, vec_normalize=vec_normalize)
    if out.startswith("minari:"):
        dataset = to_minari(buffer, out.removeprefix("minari:"), env=env, algorithm_name=args.policy)
        written = f"the local Minari dataset {dataset.spec.dataset_id!r}"
    elif out.endswith(".pkl"):
        from stable_baselines3.common.save_util import save_to_pkl

        save_to_pkl(out, buffer)
        written = out
    else:
        written = str(save_npz(buffer, out, env_id=args.env))
    env.close()
    print(
        f"saved {args.n} transitions of {_with_kwargs(args.env, env_kwargs)} ({args.policy}, epsilon={args.epsilon}, "
        f"seed={args.seed}) to {written}"
    )


def training_settings(args: argparse.Namespace, env_id: str | None) -> tuple[str, dict]:
    """The policy and the BCQQ keyword arguments: the conf file, then --hyperparams (later wins)."""
    settings: dict = {}
    if args.conf_file:
        settings.update(load_conf_file(args.conf_file, env_id))
    for key, value in parse_hyperparams(args.hyperparams or []).items():
        merge_setting(settings, key, value)
    policy = settings.pop("policy", args.policy)
    steps = settings.pop("n_timesteps", None)
    if steps is not None and args.steps is None:
        args.steps = int(steps)
    for key in ("env", "env_id", "replay_buffer", "seed", "device", "tensorboard_log", "verbose"):
        if key in settings:
            option = "--env" if key == "env_id" else f"--{key.replace('_', '-')}"
            raise CliError(f"{key} is a command-line option of train ({option}), not a hyperparameter")
    _check_bcqq_keys(settings)
    try:
        return policy, with_schedules(settings)  # rl-zoo's lin_X
    except ValueError as err:
        raise CliError(str(err)) from err


# settings of online algorithms' data collection and of rl-zoo's env set-up, which an offline algorithm does not have
_ONLINE_SETTINGS = {
    "buffer_size", "learning_starts", "train_freq", "gradient_steps", "exploration_fraction", "exploration_initial_eps",
    "exploration_final_eps", "optimize_memory_usage", "replay_buffer_class", "replay_buffer_kwargs", "n_steps", "n_envs",
    "normalize", "env_wrapper", "frame_stack", "vec_env_wrapper", "callback", "max_grad_norm",
}  # fmt: skip


def _check_bcqq_keys(settings: dict) -> None:
    """Refuse, in one line, the settings ``BCQQ(...)`` does not take (an rl-zoo DQN file has several)."""
    from sb3_bcqq.bcqq.bcqq import BCQQ
    from sb3_bcqq.bcqq.policies import BCQQPolicy

    options = {"policy", "env", "replay_buffer", "seed", "device", "tensorboard_log", "verbose", "_init_setup_model"}
    taken = sorted(set(BCQQ.arguments()) - options)
    policy_options = BCQQPolicy.option_names()
    online = [key for key in settings if key in _ONLINE_SETTINGS]
    nested = [key for key in settings if key in policy_options and key not in taken]
    other = [key for key in settings if key not in taken and key not in _ONLINE_SETTINGS and key not in nested]
    reasons = []
    if nested:
        reasons.append(
            f"{', '.join(nested)} {'is a policy option' if len(nested) == 1 else 'are policy options'}: set "
            f"{', '.join(f'policy_kwargs.{key}' for key in nested)} instead"
        )
    if online:
        reasons.append(
            f"{', '.join(online)} configure{'s' if len(online) == 1 else ''} an online algorithm's data collection, which "
            "BCQQ (it trains on a fixed dataset) does not have"
        )
    if other:
        reasons.append(
            f"{', '.join(other)} {'is' if len(other) == 1 else 'are'} not among BCQQ's settings ({', '.join(taken)})"
        )
    if online or other:
        reasons[-1] += f"; remove {'it' if len(online) + len(other) == 1 else 'them'}"
    if reasons:
        raise CliError("; ".join(reasons))


RUN_RECORD = "run.json"  # in OUT_checkpoints/: what a run was started with, for --resume


def _latest_state(out: pathlib.Path, checkpoint_dir: pathlib.Path, final: int | None) -> tuple[pathlib.Path, int] | None:
    """The saved state of a run with the most steps: its newest checkpoint, or its model ``out`` where the run's
    record says the run saved it (``final``: its step; a model left by a run that --overwrite replaced is not it)."""
    from sb3_bcqq.common.models import saved_data

    states = [(p, int(p.stem.split("_")[-2])) for p in checkpoint_dir.glob("bcqq_*_steps.zip")]
    if final is not None and out.exists() and int(saved_data(out)["num_timesteps"]) == final:
        states.append((out, final))
    return max(states, key=lambda state: state[1]) if states else None


def _state_to_resume(
    record: dict, out: pathlib.Path, checkpoint_dir: pathlib.Path, steps: int
) -> tuple[pathlib.Path, int] | None:
    """The saved state ``--resume`` continues from and its step, after checking that the command is the run's;
    ``None`` (and a line saying why) where there is nothing to train."""
    import json

    saved = json.loads((checkpoint_dir / RUN_RECORD).read_text())
    changed = [key for key in record if saved.get(key) != record[key]]
    if changed:
        what = "; ".join(
            "the data (another file, or other transitions)"
            if key == "data"
            else f"{key}: the run's {saved.get(key)!r}, this command's {record[key]!r}"
            for key in changed
        )
        raise CliError(f"--resume: this command differs from the run in {checkpoint_dir} in {what}; give the run's")
    if saved.get("stopped_at") is not None:
        print(f"the run in {out} stopped at {saved['stopped_at']} steps on its --stop-at: nothing to train")
        return None
    state = _latest_state(out, checkpoint_dir, saved.get("final"))
    if state is None:
        raise CliError(f"--resume: {checkpoint_dir} holds no checkpoint yet; start the run again with --overwrite")
    if state[1] >= steps:
        print(f"the run in {out} is at {state[1]} steps (--steps {steps}): nothing to train")
        return None
    return state


def _train_callbacks(
    args: argparse.Namespace,
    buffer: Any,
    eval_id: str | None,
    eval_kwargs: dict,
    eval_dir: pathlib.Path,
    checkpoint_dir: pathlib.Path,
    resumed_at: int,
) -> list:
    """Seeded evaluation (with --stop-at) and checkpoints, on the schedule of a run from step 0."""
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, StopTrainingOnRewardThreshold

    from sb3_bcqq.data import check_matching_spaces
    from sb3_bcqq.evaluation import SeededEvalCallback

    callbacks: list[BaseCallback] = []
    if eval_id is not None:
        from sb3_bcqq.common.envs import make_env

        eval_env = make_env(eval_id, eval_kwargs)
        owner = f"eval env {_with_kwargs(eval_id, eval_kwargs)}"
        check_matching_spaces(buffer, eval_env.observation_space, eval_env.action_space, owner=owner)
        stop = None if args.stop_at is None else StopTrainingOnRewardThreshold(args.stop_at, verbose=args.verbose)
        evaluation = SeededEvalCallback(
            eval_env,
            seed=args.eval_seed,
            callback_on_new_best=stop,
            n_eval_episodes=args.eval_episodes,
            eval_freq=args.eval_freq,
            log_path=str(eval_dir),
            best_model_save_path=str(eval_dir),
            deterministic=True,
            verbose=args.verbose,
        )
        evaluation.continue_from(resumed_at)
        callbacks.append(evaluation)
    if args.save_freq:
        checkpoints = CheckpointCallback(args.save_freq, str(checkpoint_dir), name_prefix="bcqq")
        checkpoints.n_calls = resumed_at  # one call per gradient step: the run's own schedule
        callbacks.append(checkpoints)
    return callbacks


def _train_outputs(args: argparse.Namespace, evaluating: bool) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path]:
    """The model's file, the evaluation folder and the checkpoint folder of ``train``, checked before any work: a new
    run replaces an earlier one's files only with --overwrite (and then removes them all, so that no later --resume
    takes one up); --resume needs the run's record."""
    if args.resume and args.overwrite:
        raise CliError("--resume continues the run in --out and --overwrite starts it again: give one of them")
    out = model_file(args.out, overwrite=args.overwrite or args.resume)
    stem = out.with_suffix("")
    eval_dir, checkpoint_dir = stem.parent / f"{stem.name}_eval", stem.parent / f"{stem.name}_checkpoints"
    if args.resume:
        if not (checkpoint_dir / RUN_RECORD).exists():
            raise CliError(f"--resume: {checkpoint_dir} holds no run to continue (a run saves one with --save-freq N)")
        return out, eval_dir, checkpoint_dir
    for folder, used in ((eval_dir, evaluating), (checkpoint_dir, bool(args.save_freq))):
        if used:
            output_folder(folder, args.overwrite)
    if args.overwrite:
        stale = [*checkpoint_dir.glob("bcqq_*_steps.zip"), checkpoint_dir / RUN_RECORD]
        for path in [*stale, eval_dir / "evaluations.npz", eval_dir / "best_model.zip"]:
            path.unlink(missing_ok=True)
    return out, eval_dir, checkpoint_dir


def _training_env_kwargs(args: argparse.Namespace, buffer: Any, env_id: str | None, configured: Any) -> dict:
    """The env keyword arguments ``train`` records with the model: the data's (where --env is its env), updated by the
    settings' ``env_kwargs``, then by --env-kwargs (the option alone: the registered env); the env they make must be
    one the data fits."""
    from sb3_bcqq.common.envs import check_env_kwargs
    from sb3_bcqq.common.spaces import env_spaces
    from sb3_bcqq.data import check_matching_spaces
    from sb3_bcqq.data.buffers import env_id_of, env_kwargs_of

    data_env = env_id_of(buffer)
    base = env_kwargs_of(buffer) if env_id == data_env else {}
    if configured is not None:
        base = {**base, **check_env_kwargs(configured, "the settings' env_kwargs")}
    given = over_env_kwargs(args.env_kwargs, base)
    if (given is not None or configured is not None) and env_id is None:
        raise CliError("env kwargs are the arguments of an env: pass --env ID too (the data records none)")
    env_kwargs = given if given is not None else base
    if args.env is not None or given is not None or configured is not None:  # recorded for evaluate: the data fits it
        assert env_id is not None
        owner = f"--env {_with_kwargs(env_id, env_kwargs)}"
        check_matching_spaces(buffer, *env_spaces(env_id, env_kwargs), owner=owner)
    return env_kwargs


def _evaluation_options(args: argparse.Namespace) -> bool:
    """Whether ``train`` evaluates: any evaluation option turns evaluations on (every 1000 steps unless
    ``--eval-freq`` says otherwise); fills in the defaults of ``--eval-episodes`` and ``--eval-seed`` and checks the
    counts."""
    evaluating = bool(args.eval_freq) or any(
        value is not None for value in (args.stop_at, args.eval_env, args.eval_episodes, args.eval_seed)
    )
    args.eval_episodes = 10 if args.eval_episodes is None else args.eval_episodes
    args.eval_seed = 1000 if args.eval_seed is None else args.eval_seed
    if evaluating and args.eval_freq == 0:
        args.eval_freq = 1000
    for option, least in (("eval_freq", 0), ("save_freq", 0), ("log_interval", 0), ("eval_episodes", 1), ("eval_seed", 0)):
        if getattr(args, option) < least:
            raise CliError(f"--{option.replace('_', '-')} must be >= {least}, got {getattr(args, option)}")
    return evaluating


def _run_record(
    args: argparse.Namespace,
    data: str,
    env_id: str | None,
    env_kwargs: dict | None,
    policy: str,
    settings: dict,
    eval_id: str | None,
) -> dict:
    """Everything that decides a ``train`` run's models and evaluations, which ``--resume`` compares (not ``--steps``:
    a run may go on): the data's fingerprint, the env, the policy and its settings, the seed, the evaluation."""
    import json

    return dict(
        data=data,
        env=env_id,
        **(dict(env_kwargs=env_kwargs) if env_kwargs else {}),
        policy=policy,
        settings=json.loads(json.dumps(settings, sort_keys=True, default=repr)),
        seed=args.seed,
        evaluation=dict(
            env=eval_id, every=args.eval_freq, episodes=args.eval_episodes, seed=args.eval_seed, stop_at=args.stop_at
        )
        if eval_id is not None
        else None,
    )


def _learn(
    args: argparse.Namespace, model: Any, steps: int, callbacks: list, out: pathlib.Path, checkpoint_dir: pathlib.Path
) -> None:
    """``model.learn`` for ``train``; on Ctrl-C it says where the run can continue from and exits with status 130."""
    try:
        model.learn(
            steps,
            callback=callbacks or None,
            progress_bar=args.progress,
            log_interval=args.log_interval,
            reset_num_timesteps=not args.resume,
        )
    except KeyboardInterrupt:
        state = _latest_state(out, checkpoint_dir, None) if args.save_freq or args.resume else None
        where = "no checkpoint yet (--save-freq N saves them)" if state is None else f"the newest checkpoint {state[0]}"
        hint = "; the same command with --resume continues from it" if state is not None else ""
        print(f"\n{PROG} train: interrupted at step {model.num_timesteps}, {where}{hint}", file=sys.stderr)
        raise SystemExit(130) from None


def cmd_train(args: argparse.Namespace) -> None:
    import json

    from sb3_bcqq.bcqq.bcqq import BCQQ
    from sb3_bcqq.data.buffers import buffer_fingerprint, env_id_of

    evaluating = _evaluation_options(args)
    out, eval_dir, checkpoint_dir = _train_outputs(args, evaluating)
    buffer = load_data(args.data, args.n_actions)
    env_id = args.env or env_id_of(buffer)
    policy, settings = training_settings(args, env_id)
    env_kwargs = _training_env_kwargs(args, buffer, env_id, settings.pop("env_kwargs", None))
    steps = args.steps if args.steps is not None else 10_000
    if steps < 1:
        raise CliError(f"--steps must be >= 1, got {steps}")
    if evaluating and args.eval_freq > steps:
        print(
            f"note: evaluations run every {args.eval_freq} steps, beyond --steps {steps}: none will run (set --eval-freq)",
            file=sys.stderr,
        )
    eval_id = (args.eval_env or env_id) if evaluating else None
    if evaluating and eval_id is None:
        raise CliError("evaluation needs an env: pass --eval-env ID (the data records none)")
    record = _run_record(args, buffer_fingerprint(buffer), env_id, env_kwargs, policy, settings, eval_id)
    resumed_at = 0
    if args.resume:
        state = _state_to_resume(record, out, checkpoint_dir, steps)
        if state is None:
            return
        path, resumed_at = state
        model = BCQQ.load(path, replay_buffer=buffer, device=args.device, tensorboard_log=args.tensorboard_log)
        model.verbose = args.verbose
    else:
        model = BCQQ(
            policy,
            None,
            replay_buffer=buffer,
            env_id=env_id,
            env_kwargs=env_kwargs,
            tensorboard_log=args.tensorboard_log,
            verbose=args.verbose,
            seed=args.seed,
            device=args.device,
            **settings,
        )
    eval_kwargs = env_kwargs if eval_id == env_id else {}  # another --eval-env is made with its own defaults
    callbacks = _train_callbacks(args, buffer, eval_id, eval_kwargs, eval_dir, checkpoint_dir, resumed_at)
    if args.save_freq and not args.resume:
        checkpoint_dir.mkdir(parents=True, exist_ok=True)
        (checkpoint_dir / RUN_RECORD).write_text(json.dumps(record, indent=1) + "\n")
    start = time.perf_counter()
    _learn(args, model, steps - resumed_at, callbacks, out, checkpoint_dir)
    model.save(out)
    if (checkpoint_dir / RUN_RECORD).exists():  # the model's step; ended by --stop-at, a --resume does not train on
        ended = dict(record, final=model.num_timesteps)
        if model.num_timesteps < steps:
            ended["stopped_at"] = model.num_timesteps
        (checkpoint_dir / RUN_RECORD).write_text(json.dumps(ended, indent=1) + "\n")
    done = f"{model.num_timesteps - resumed_at} gradient steps" + (f" (from step {resumed_at})" if resumed_at else "")
    print(f"trained {done} in {time.perf_counter() - start:.0f} s; saved the model to {out}")


def cmd_evaluate(args: argparse.Namespace) -> None:
    from sb3_bcqq.bcqq.bcqq import BCQQ
    from sb3_bcqq.common.models import algorithm_of
    from sb3_bcqq.evaluation import evaluate_seeded

    path = pathlib.Path(args.model)
    if not path.exists() and not path.with_suffix(".zip").exists():
        raise CliError(f"no model at {path}")
    if args.episodes < 1:
        raise CliError(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        raise CliError(f"--seed must be >= 0 (episode i is reset with seed + i), got {args.seed}")
    try:
        found = algorithm_of(path if path.exists() else path.with_suffix(".zip"))
    except ValueError:  # the zip does not tell: --algo says it
        if args.algo is None:
            raise
        found = args.algo.lower()
    if found == "bcqq":
        if args.vecnormalize not in (None, "none"):
            raise CliError("--vecnormalize is for SB3 models; a BCQQ model learnt on its data's own observations")
        model = BCQQ.load(path, device="cpu")
        recorded = getattr(model, "env_id", None)
        env_id = args.env or recorded
        if env_id is None:
            raise CliError(f"{path} records no environment (it was trained without one): pass --env ID")
        if args.env and recorded and args.env != recorded:
            raise CliError(
                f"{path} was trained on data of {recorded}, not {args.env}; evaluate it on {recorded} (leave out --env)"
            )
        recorded_kwargs = getattr(model, "env_kwargs", None) or {}
        env_kwargs = _evaluation_kwargs(over_env_kwargs(args.env_kwargs, recorded_kwargs), recorded_kwargs)
        actor = model
    else:  # an online algorithm's model, e.g. the behaviour policy of a dataset, on the same seeded episodes
        if args.env is None:
            raise CliError(f"{path} is not a BCQQ model and records no environment: pass --env ID")
        env_id, env_kwargs = args.env, _policy_env_kwargs(args.env_kwargs, str(path), args.env)
        actor = _behaviour(str(path), args.algo, env_id)
        vec_normalize = _vec_normalize_file(args.vecnormalize, str(path), env_id)
        if vec_normalize is not None:
            print(f"the model sees observations normalised with {vec_normalize}")
            actor = _normalised(actor, vec_normalize, env_id, env_kwargs)
    returns = evaluate_seeded(actor, env_id, args.episodes, args.seed, env_kwargs=env_kwargs)
    print(
        f"{_with_kwargs(env_id, env_kwargs)}, {args.episodes} episodes (seeds {args.seed}..{args.seed + args.episodes - 1}): "
        f"mean {returns.mean():.1f} +- {returns.std():.1f}, min {returns.min():.0f}, max {returns.max():.0f}"
    )


def _evaluation_kwargs(given: dict | None, recorded: dict) -> dict:
    """The keyword arguments ``evaluate`` makes a BCQQ model's env with: those its data's env was made with, or
    --env-kwargs over them (said when they differ: the model is then evaluated in an env other than its data's)."""
    if given is None or given == recorded:
        return recorded
    registered = "the registered arguments"
    print(f"note: the model's data came from its env with {recorded or registered}; evaluating with {given or registered}")
    return given


def _normalised(model: Any, vec_normalize: pathlib.Path, env_id: str, env_kwargs: dict) -> Any:
    """``obs -> action`` of an SB3 model that sees its observations normalised with the given statistics; the model's
    spaces are checked against the env's first."""
    from sb3_bcqq.common.spaces import env_spaces, spaces_match
    from sb3_bcqq.data.collect import normalised_actor

    observation_space, action_space = env_spaces(env_id, env_kwargs)
    if not spaces_match(model.observation_space, model.action_space, observation_space, action_space):
        raise CliError(
            f"the model acts on {model.observation_space}, {model.action_space}; {env_id} has {observation_space}, "
            f"{action_space}: evaluate it in the env it was trained on"
        )
    return normalised_actor(model, vec_normalize, observation_space)


# ------------------------------------------------------------------------------------------------ demo
@dataclass(frozen=True)
class DemoSettings:
    """The demo's data and evaluation (the trained agents are in :func:`cmd_demo`)."""

    env: str = "CartPole-v1"
    n: int = 50
    epsilon: float = 0.1
    data_seed: int = 0
    seed: int = 0
    eval_seed: int = 10_000
    episodes: int = 10


DEMO = DemoSettings()


def cmd_demo(args: argparse.Namespace) -> None:
    """50 noisy-expert CartPole transitions -> the 42x2-parameter VQC and a 4x4 MLP (50x2 parameters), each trained by
    BCQQ with the settings of the noisy-expert experiment -> 10 episodes from reset seeds no run has used."""
    from sb3_bcqq.bcqq.bcqq import BCQQ
    from sb3_bcqq.data import noisy_expert_transitions
    from sb3_bcqq.evaluation import evaluate_seeded

    if args.data_seed < 0:
        raise CliError(f"--data-seed must be >= 0, got {args.data_seed}")
    if args.steps < 1:
        raise CliError(f"--steps must be >= 1, got {args.steps}")
    out = model_file(args.out, args.overwrite)
    d = replace(DEMO, data_seed=args.data_seed)
    print(f"1/3 collecting {d.n} transitions of the CartPole expert (epsilon {d.epsilon}, data seed {d.data_seed})")
    buffer = noisy_expert_transitions(d.n, epsilon=d.epsilon, seed=d.data_seed)
    agents: dict[str, dict[str, Any]] = {
        "BCQQ VQCPolicy (cyclic DRU)": dict(
            policy="VQCPolicy",
            learning_rate=1e-3,
            policy_kwargs=dict(angle_scaling="cartpole", optimizer_kwargs=dict(amsgrad=True)),
        ),
        "BCQQ MlpPolicy 4x4": dict(
            policy="MlpPolicy", learning_rate=3e-4, policy_kwargs=dict(net_arch=[4, 4], optimizer_kwargs=dict(amsgrad=True))
        ),
    }
    rows = []
    for i, (label, settings) in enumerate(agents.items(), start=2):
        settings = dict(settings)
        print(f"{i}/3 training {label} for {args.steps} gradient steps", flush=True)
        start = time.perf_counter()
        model = BCQQ(settings.pop("policy"), None, replay_buffer=buffer, seed=d.seed, device="cpu", **settings)
        model.learn(args.steps, progress_bar=args.progress)
        seconds = time.perf_counter() - start
        returns = evaluate_seeded(model, d.env, d.episodes, seed=d.eval_seed)
        counts = sum(p.numel() for p in model.q_net.parameters()), sum(p.numel() for p in model.generator.parameters())
        rows.append((label, f"{counts[0]}+{counts[1]}", returns, seconds))
        if i == 2:
            model.save(out)
    rng = np.random.default_rng(0)
    random_returns = evaluate_seeded(lambda o: int(rng.integers(2)), d.env, d.episodes, seed=d.eval_seed)
    print(f"\nevaluation: {d.episodes} episodes, reset seeds {d.eval_seed}..{d.eval_seed + d.episodes - 1}\n")
    print("| agent | parameters | mean return | min | max | training time |")
    print("|---|---|---|---|---|---|")
    print(f"| random policy | - | {random_returns.mean():.1f} | {random_returns.min():.0f} | {random_returns.max():.0f} | - |")
    for label, params, returns, seconds in rows:
        print(f"| {label} | {params} | {returns.mean():.1f} | {returns.min():.0f} | {returns.max():.0f} | {seconds:.0f} s |")
    print(f"\nthe quantum agent is saved to {out} (BCQQ.load('{out}'))")


# ------------------------------------------------------------------------------------------------ experiments
def cmd_experiment(args: argparse.Namespace) -> None:
    _check_experiment_options(args)
    if args.action == "list":
        from sb3_bcqq.experiments.spec import shipped_specs

        for name in shipped_specs():
            print(name)
    elif args.action == "report":
        from sb3_bcqq.experiments.results import write_report

        print(write_report(args.target))
    else:
        _run_experiment(args)


def _check_experiment_options(args: argparse.Namespace) -> None:
    """Refuse the options of ``experiment run`` on the other actions, an argument of ``list``, and bad run options."""
    run_only = [
        flag
        for flag, given in (
            ("--out", args.out is not None),
            ("--workers", args.workers is not None),
            ("--address", args.address is not None),
            ("--resume", args.resume),
            ("--agents", args.agents is not None),
        )
        if given
    ]
    if args.action != "run" and run_only:
        raise CliError(f"experiment {args.action} takes no {', '.join(run_only)} (options of experiment run)")
    if args.action == "list" and args.target is not None:
        raise CliError(f"experiment list takes no argument, got {args.target!r}")
    if args.action != "run":
        return
    if args.out is None:
        raise CliError("experiment run needs --out DIR (the folder of the run's checkpoints and results)")
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}")
    if not 0 <= args.verbose <= 3:
        raise CliError(f"--verbose must lie in 0..3 (Ray Tune's levels), got {args.verbose}")


def _run_experiment(args: argparse.Namespace) -> None:
    """``experiment run``: the run, then one line on what it did and the failed trials' errors; exit status 1 where a
    trial failed or is left unfinished."""
    from sb3_bcqq.experiments.runner import run_experiment

    agents = None if args.agents is None else [a for a in args.agents.split(",") if a]
    summary = run_experiment(
        args.target,
        args.out,
        workers=args.workers,
        address=args.address,
        resume=args.resume,
        verbose=args.verbose,
        agents=agents,
    )
    left = f", {summary.left} left for a later --resume (not in --agents)" if summary.left else ""
    stopped = "".join(
        f", {len(keys)} {what} (--resume continues them)"
        for keys, what in ((summary.unfinished, "stopped before their end"), (summary.not_started, "not started"))
        if keys
    )
    if summary.added:
        print(f"{args.target} adds {summary.added} trial{'s' * (summary.added != 1)} to the run in {summary.out}")
    ran = len(summary.completed)
    print(
        f"{ran} trial{'s' * (ran != 1)} run, {summary.already_done} already done, {len(summary.failed)} failed"
        f"{stopped}{left} ({summary.wall_s:.0f} s); results in {summary.out}"
    )
    for key, error in summary.failed.items():
        print(f"failed: {key}: {error}", file=sys.stderr)
    if summary.failed or summary.unfinished or summary.not_started:
        raise SystemExit(1)


# ------------------------------------------------------------------------------------------------ parser
def _env_kwargs_option(parser: argparse.ArgumentParser, help_text: str) -> None:
    parser.add_argument("--env-kwargs", nargs="*", default=None, metavar="KEY:VALUE", help=help_text)


def _add_collect(sub: Any) -> None:
    """The ``collect`` command and its options."""
    p = sub.add_parser("collect", help="collect a dataset with a behaviour policy")
    p.add_argument("--env", default="CartPole-v1", help="gymnasium id")
    p.add_argument("--n", type=int, default=1000, help="number of transitions")
    p.add_argument(
        "--policy", default="random", help="'random', 'expert' (CartPole-v1) or a saved SB3 / sb3-contrib model .zip"
    )
    p.add_argument("--algo", default=None, help="the algorithm of --policy (default: read from the zip), e.g. dqn, ppo, qrdqn")
    p.add_argument("--epsilon", type=float, default=0.0, help="probability of a uniformly random action")
    p.add_argument("--seed", type=int, default=0, help="fixes the dataset: resets, random actions, epsilon draws (default 0)")
    p.add_argument("--out", default="data.npz", help="FILE.npz, FILE.pkl (an SB3 ReplayBuffer) or minari:NAMESPACE/NAME-vN")
    p.add_argument(
        "--vecnormalize",
        default=None,
        help="observation statistics the --policy model was trained with (VecNormalize.save's file); default: "
        "rl-zoo's MODEL_FOLDER/ENV_ID/vecnormalize.pkl where it exists; 'none': none",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file (refused without it)")
    _env_kwargs_option(p, "the env's keyword arguments, e.g. sutton_barto_reward:True (recorded with the data)")
    p.set_defaults(func=cmd_collect)


def _add_train(sub: Any) -> None:
    """The ``train`` command and its options."""
    p = sub.add_parser("train", help="train BCQQ on a dataset")
    p.add_argument("--data", required=True, help="FILE.npz, FILE.pkl, FILE.h5 (d3rlpy), minari:ID or a Minari dataset folder")
    p.add_argument(
        "--policy", default="VQCPolicy", choices=["MlpPolicy", "VQCPolicy"], help="BCQQ's policy (default VQCPolicy)"
    )
    p.add_argument("--steps", type=int, default=None, help="gradient steps (default 10,000)")
    p.add_argument(
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="KEY:VALUE",
        help="BCQQ and policy options, e.g. batch_size:64 gamma:0.95 policy_kwargs.net_arch:[64,64]",
    )
    p.add_argument(
        "--conf-file", default=None, help="a YAML file of the same options (rl-zoo's layout works too, and its lin_X rates)"
    )
    p.add_argument("--env", default=None, help="the env id to record with the model (default: the data's)")
    _env_kwargs_option(
        p,
        "the env's keyword arguments to record with the model, over the data's (--env-kwargs alone: the registered env); "
        "an --eval-env of the same id gets them",
    )
    p.add_argument("--n-actions", type=int, default=None, help="number of actions, for data that does not record it")
    p.add_argument("--eval-env", default=None, help="evaluate during training in this env (default: the data's env)")
    p.add_argument("--eval-freq", type=int, default=0, help="evaluate every this many steps (SeededEvalCallback)")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation (default 10)")
    p.add_argument(
        "--eval-seed", type=int, default=None, help="every evaluation resets episode i with this seed + i (default 1000)"
    )
    p.add_argument("--stop-at", type=float, default=None, help="stop when an evaluation's mean return reaches this")
    p.add_argument("--tensorboard-log", default=None, help="a folder for TensorBoard logs (the extra: sb3-bcqq[extra])")
    p.add_argument("--log-interval", type=int, default=1000, help="dump the logs every this many steps")
    p.add_argument("--save-freq", type=int, default=0, help="save a checkpoint every this many steps")
    p.add_argument("--device", default="auto", help="torch device (default auto: CUDA where there is one)")
    p.add_argument("--seed", type=int, default=None, help="fixes the networks, the mini-batches, SPSA's directions and shots")
    p.add_argument(
        "-v", "--verbose", type=int, default=0, nargs="?", const=1, help="0 quiet (default), 1 SB3's logs (-v), 2 debug"
    )
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument(
        "--out",
        default="bcqq_model.zip",
        help="the model's .zip; evaluation writes OUT_eval/ (evaluations.npz, best_model.zip), --save-freq OUT_checkpoints/",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing output files (refused without it)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run of --out (the same command, started with --save-freq) from its last saved state, "
        "exactly as if it had not stopped; a larger --steps trains it on",
    )
    p.set_defaults(func=cmd_train)


def _add_evaluate(sub: Any) -> None:
    """The ``evaluate`` command and its options."""
    p = sub.add_parser("evaluate", help="evaluate a saved model on seeded episodes")
    p.add_argument(
        "--model",
        required=True,
        help="a saved BCQQ model (.zip), or an SB3 / sb3-contrib one (e.g. the data's behaviour policy)",
    )
    p.add_argument("--algo", default=None, help="the algorithm of an SB3 --model (default: read from the zip)")
    p.add_argument("--env", default=None, help="default: the env a BCQQ model's data came from (needed for other models)")
    _env_kwargs_option(
        p, "the env's keyword arguments, over those a BCQQ model's data came with (--env-kwargs alone: the registered env)"
    )
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i")
    p.add_argument(
        "--vecnormalize",
        default=None,
        help="observation statistics an SB3 --model was trained with; default: rl-zoo's MODEL_FOLDER/ENV_ID/vecnormalize.pkl "
        "where it exists; 'none': none",
    )
    p.set_defaults(func=cmd_evaluate)


def _add_demo(sub: Any) -> None:
    """The ``demo`` command and its options."""
    p = sub.add_parser(
        "demo", help="the main job in about 3 minutes: the VQC against a 4x4 MLP on 50 noisy-expert transitions"
    )
    p.add_argument("--steps", type=int, default=20_000, help="gradient steps per agent")
    p.add_argument("--data-seed", type=int, default=DEMO.data_seed, help="which noisy-expert dataset (README: 0)")
    p.add_argument("--out", default="bcqq_demo.zip", help="where the quantum agent is saved (default bcqq_demo.zip)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file (refused without it)")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.set_defaults(func=cmd_demo)


def _add_experiment(sub: Any) -> None:
    """The ``experiment`` command and its options."""
    p = sub.add_parser("experiment", help="run an experiment spec on Ray Tune, or rebuild its report")
    p.add_argument(
        "action",
        choices=["run", "report", "list"],
        help="run a spec, rebuild a run's summary and plots, list the shipped specs",
    )
    p.add_argument(
        "target", nargs="?", default=None, help="run: a spec file or a shipped spec's name; report: the run's folder"
    )
    p.add_argument("--out", default=None, help="the run's folder")
    p.add_argument("--workers", type=int, default=None, help="trials at a time on a local Ray (default: the CPU count)")
    p.add_argument("--address", default=None, help="join a Ray cluster (auto, HOST:PORT) instead of a local Ray")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--agents", default=None, help="run only these agents' trials, comma-separated (the rest stay for --resume)"
    )
    p.add_argument("-v", "--verbose", type=int, default=1, help="Ray Tune's progress output, 0 (warnings) to 3 (default 1)")
    p.set_defaults(func=cmd_experiment)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Offline discrete BCQ with variational quantum circuits (BCQQ)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: these networks are small)")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (_add_collect, _add_train, _add_evaluate, _add_demo, _add_experiment):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = f"{PROG} {args.command}"
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.command == "experiment" and args.action in ("run", "report") and args.target is None:
        parser.error(f"experiment {args.action} needs a {'spec' if args.action == 'run' else 'folder'}")
    th.set_num_threads(args.threads)
    if "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())  # env ids such as my_module:MyEnv-v0 find my_module here, as python -m does
    try:
        args.func(args)
    except (CliError, ValueError, TypeError, FileNotFoundError, ImportError, KeyError, gym_error.Error) as err:
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"{command}: error: {message}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(f"\n{command}: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main(sys.argv[1:])
