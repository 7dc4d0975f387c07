from sb3_bcqq.cli import main


def test_collect_train_evaluate_and_demo(tmp_path, capsys):
    data = tmp_path / "d.npz"
    main(["collect", "--n", "50", "--policy", "expert", "--epsilon", "0.1", "--out", str(data)])
    model = tmp_path / "m.zip"
    main(["train", "--data", str(data), "--steps", "20", "--out", str(model), "--policy", "MlpPolicy"])
    main(["evaluate", "--model", str(model), "--episodes", "2"])
    main(["demo", "--steps", "30", "--out", str(tmp_path / "demo.zip")])
    out = capsys.readouterr().out
    assert "saved 50 transitions" in out and "2 episodes (seeds 1000..1001)" in out
    assert "| BCQQ VQCPolicy | 42+42 |" in out and (tmp_path / "demo.zip").exists()
