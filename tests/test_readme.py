"""The README's API example runs as it is written, on a smaller budget."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).parent.parent / "README.md"


def test_the_readme_api_example_runs(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    example = next(b for b in blocks if "model.learn(" in b and "BCQQ.load(" in b)
    budget = {"model.learn(20_000, progress_bar=True)": "model.learn(20, progress_bar=True)"}
    budget["model.learn(1_000, reset_num_timesteps=False)"] = "model.learn(5, reset_num_timesteps=False)"
    for line, smaller in budget.items():
        assert line in example  # the budgets this test shrinks are the README's
        example = example.replace(line, smaller)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(example, str(README), "exec"), namespace)  # the README's own code
    assert (tmp_path / "bcqq.zip").exists() and namespace["model"].num_timesteps == 25
    assert namespace["actions"].shape == (3,) and set(namespace["actions"].tolist()) <= {0, 1}
    returns = np.array(re.findall(r"[\d.]+", capsys.readouterr().out.splitlines()[-1]), dtype=float)
    assert len(returns) == 10 and (returns >= 1).all()  # ten evaluated CartPole episodes
