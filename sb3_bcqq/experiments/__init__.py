"""Experiments as specs (YAML), run on Ray Tune with per-trial checkpoints, summarised with rliable (optional extra
``experiments``). The paper's experiments ship as specs: ``sb3_bcqq/experiments/specs/``."""

from sb3_bcqq.experiments.spec import ExperimentSpec, SpecError, Trial, load_spec, shipped_specs

__all__ = ["ExperimentSpec", "SpecError", "Trial", "load_spec", "shipped_specs"]
