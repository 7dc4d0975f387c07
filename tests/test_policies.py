"""The policies: acting, the VQC's angles, parameter counts, how evaluation runs its networks."""

import warnings

import numpy as np
import pytest
import torch as th

from sb3_bcqq import BCQQ, MlpPolicy, VQCPolicy, collect_transitions, noisy_expert_transitions
from sb3_bcqq.bcqq.losses import allowed_actions


def test_parameter_counts_of_the_paper():
    buffer = collect_transitions("CartPole-v1", 10, seed=0)

    def count(module):
        return sum(p.numel() for p in module.parameters())

    big = BCQQ("MlpPolicy", None, replay_buffer=buffer)
    small = BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[5, 5]))
    quantum = BCQQ("VQCPolicy", None, replay_buffer=buffer)
    assert (count(big.q_net), count(big.generator)) == (67586, 67586)
    assert (count(small.q_net), count(small.generator)) == (67, 67)
    assert (count(quantum.q_net), count(quantum.generator)) == (42, 42)


def test_stochastic_predict_explores_among_the_allowed_actions():
    rng = np.random.default_rng(0)
    data = collect_transitions("Acrobot-v1", 200, seed=0)
    model = BCQQ("MlpPolicy", None, replay_buffer=data, seed=0, threshold=0.3, policy_kwargs=dict(net_arch=[16]))
    model.learn(50)
    obs = rng.normal(size=(400, 6)).astype(np.float32)
    with th.no_grad():
        allowed = allowed_actions(model.policy.generator(th.as_tensor(obs)), model.threshold).numpy()
    greedy, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(model.predict(obs)[0], greedy)  # SB3's default deterministic=False: exploration rate 0
    model.policy.exploration_rate = 1.0
    th.manual_seed(0)
    sampled, _ = model.predict(obs, deterministic=False)
    assert allowed[np.arange(400), sampled].all() and allowed[np.arange(400), greedy].all()
    several = allowed.sum(1) > 1
    assert several.any() and (sampled[several] != greedy[several]).any()  # not the greedy action every time
    only = ~several
    assert np.array_equal(sampled[only], greedy[only])  # one allowed action: no choice
    with pytest.raises(ValueError, match="exploration_rate"):
        BCQQ("MlpPolicy", None, replay_buffer=data, policy_kwargs=dict(exploration_rate=2.0))


def test_angles_are_what_the_circuit_uploads(cartpole_buffer):
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0)
    model.learn(1)
    obs = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32)
    angles = model.policy.angles(obs)
    assert angles.shape == (7, 4) and np.all(np.abs(angles) < np.pi)
    net = model.policy.q_net
    expected = net.vqc(th.as_tensor(angles))
    th.testing.assert_close(net(th.as_tensor(obs)), expected)
    assert model.policy.angles(obs[0]).shape == (1, 4)
    with pytest.raises(ValueError, match="VQC network"):
        BCQQ("MlpPolicy", None, replay_buffer=cartpole_buffer).policy.angles(obs)


def test_joint_evaluation_runs_where_it_applies(cartpole_buffer):
    model = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=dict(angle_scaling="minmax"))
    model.policy.prepare(cartpole_buffer.observations[:, 0])
    assert model.policy.joint_evaluation
    model.policy.q_net_target.vqc.set_estimator(shots=100)  # what a callback calling set_estimates does
    assert not model.policy.joint_evaluation
    model.policy.q_net_target.vqc.set_estimator()
    assert model.policy.joint_evaluation
    model.policy.generator.scaling.data_max += 1.0  # other angles: one call per network, from the next prepare on
    model.policy.prepare(cartpole_buffer.observations[:, 0])
    assert not model.policy.joint_evaluation
    for kwargs in (
        dict(generator_network="mlp"),
        dict(vqc_kwargs=dict(gradient_method="parameter-shift")),
        dict(vqc_kwargs=dict(gradient_method="spsa")),
        dict(input_map="linear"),
    ):
        other = BCQQ("VQCPolicy", None, replay_buffer=cartpole_buffer, seed=0, policy_kwargs=kwargs)
        other.policy.prepare(cartpole_buffer.observations[:, 0])
        assert not other.policy.joint_evaluation, kwargs


def test_options_for_networks_the_policy_does_not_have_warn():
    buffer = noisy_expert_transitions(50, epsilon=0.1, seed=0)
    with pytest.warns(UserWarning, match=r"net_arch shapes networks this policy does not have \(Q-network 'vqc', gen"):
        BCQQ("VQCPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[32]))
    with pytest.warns(UserWarning, match=r"vqc_kwargs, input_map shape networks .* \(Q-network 'mlp', generator 'mlp'\)"):
        BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(vqc_kwargs=dict(n_qubits=2), input_map="linear"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a mixed policy uses both
        mixed = BCQQ("VQCPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[8], generator_network="mlp"))
    assert [m.out_features for m in mixed.policy.generator.modules() if isinstance(m, th.nn.Linear)] == [8, 2]


def test_unknown_policy_options_are_named_with_where_they_belong():
    buffer = noisy_expert_transitions(20, epsilon=0.1, seed=0)
    for policy, options, message in (
        (
            "VQCPolicy",
            dict(n_qubits=8),
            r"policy_kwargs 'n_qubits': not an option of the policy VQCPolicy; n_qubits is an argument of the VQC: "
            r"policy_kwargs=dict\(vqc_kwargs=dict\(n_qubits=...\)\) \(its options: activation_fn, angle_scaling, ",
        ),
        ("MlpPolicy", dict(gamma=0.9), r"'gamma': not an option of the policy BCQQPolicy; gamma is an argument of BCQQ: "),
        ("MlpPolicy", dict(netarch=[4]), r"'netarch': not an option of the policy BCQQPolicy; did you mean 'net_arch'\? "),
        ("VQCPolicy", dict(n_layer=3), r"'n_layer': .*; did you mean policy_kwargs=dict\(vqc_kwargs=dict\(n_layers=...\)\)"),
        ("VQCPolicy", dict(zz=1, n_qubits=8), r"policy_kwargs 'n_qubits', 'zz': not an option of the policy VQCPolicy; n_q"),
    ):
        with pytest.raises(ValueError, match=message):
            BCQQ(policy, None, replay_buffer=buffer, policy_kwargs=options)

    class WithOptions(VQCPolicy):  # a subclass that takes keyword arguments of its own is left to them
        def __init__(self, *args, width: int = 1, **kwargs):
            self.width = width
            super().__init__(*args, **kwargs)

    assert BCQQ(WithOptions, None, replay_buffer=buffer, policy_kwargs=dict(width=3)).policy.width == 3


def test_mlp_options_torch_would_fail_on_are_named():
    buffer = noisy_expert_transitions(20, epsilon=0.1, seed=0)
    for net_arch in ([64.5], "64", 64, [0], [-3], dict(pi=[64], qf=[64])):
        with pytest.raises(
            ValueError, match=r"net_arch must be a list of hidden-layer sizes \(integers >= 1; \[\] for none\)"
        ):
            BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=net_arch))
    for activation_fn in ("relu", th.relu):
        with pytest.raises(ValueError, match=r"activation_fn must be a torch.nn module class, e.g. torch.nn.ReLU"):
            BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(activation_fn=activation_fn))
    with pytest.raises(ValueError, match="exploration_rate must lie in"):
        BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(exploration_rate="0.1"))
    with pytest.raises(ValueError, match=r"output_lr_scale must be a number >= 0 \(0 freezes the VQC output weights\)"):
        BCQQ("VQCPolicy", None, replay_buffer=buffer, policy_kwargs=dict(output_lr_scale=-1))  # gradient ascent
    for vqc_kwargs, message in (
        (dict(n_layer=3), r"vqc_kwargs 'n_layer': not an argument of the VQC \(its arguments: encoding, .*n_layers,"),
        (dict(n_outputs=3), r"vqc_kwargs 'n_outputs' is set by the network \(one per action\)"),  # not a TypeError
        (dict(n_inputs=3), r"vqc_kwargs 'n_inputs' is set by the network \(the features, or n_qubits with an input"),
        ([3], r"vqc_kwargs must be a dict of VQC arguments, got \[3\]"),
    ):
        with pytest.raises(ValueError, match=message):
            BCQQ("VQCPolicy", None, replay_buffer=buffer, policy_kwargs=dict(vqc_kwargs=vqc_kwargs))
        with pytest.raises(ValueError, match=message):  # as an experiment spec's agents are checked, building nothing
            VQCPolicy.check_options(vqc_kwargs=vqc_kwargs)
    for options, message in (
        (dict(optimizer_class="RMSprop"), r"optimizer_class must be a torch.optim.Optimizer class, e.g. torch.optim.Adam"),
        (
            dict(optimizer_kwargs=dict(amsgrd=True)),
            r"optimizer_kwargs 'amsgrd': not an argument of Adam \(its arguments: amsgrad",
        ),
        (dict(optimizer_class=th.optim.SGD, optimizer_kwargs=dict(betas=(0.9, 0.99))), "'betas': not an argument of SGD"),
        (dict(optimizer_kwargs=[("lr", 1)]), r"optimizer_kwargs must be a mapping, e.g. dict\(amsgrad=True\)"),
    ):
        with pytest.raises(TypeError, match=message):
            BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=options)
        with pytest.raises(TypeError, match=message):
            MlpPolicy.check_options(**options)
    # an option for networks the policy does not have is said (a warning; an experiment spec refuses it)
    assert "angle_scaling shapes networks this policy does not have (Q-network 'mlp', generator 'mlp')" in str(
        MlpPolicy.unused_options(angle_scaling="cartpole")
    )
    assert VQCPolicy.unused_options(angle_scaling="cartpole") is None and MlpPolicy.unused_options(net_arch=[4]) is None
    with pytest.warns(UserWarning, match="net_arch shapes networks this policy does not have"):
        BCQQ("VQCPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=[4]))
    linear = BCQQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs=dict(net_arch=(), activation_fn=th.nn.Tanh))
    assert [m.out_features for m in linear.policy.q_net.modules() if isinstance(m, th.nn.Linear)] == [2]
