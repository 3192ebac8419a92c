"""Policy v2 (models.tokenpolicy, vivla_ros.core.token_policy): demo / instruction / agent-memory features, the
copycat guard (the plan cannot see the arm), a checkpoint golden round trip, a few training steps on real sim data,
the run-time policy on a real sim frame (clamped end-effector chunk, IK to joints), and the latent actions (LAT
transitions of a known flow, datagen with latents, the LAT stage and the latent heads)."""

from __future__ import annotations

import numpy as np
import pytest
import torch


def _inputs(B=3, seed=0, **config):
    from models.tokenpolicy.config import TokenPolicyConfig
    from models.tokenpolicy.model import TokenInputs

    c = TokenPolicyConfig(**config)
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return c, TokenInputs(
        r(B, c.max_tracks, c.n_track_features),
        torch.ones(B, c.max_tracks, dtype=torch.bool),
        r(B, c.max_keyframes, c.n_keyframe_features),
        torch.ones(B, c.max_keyframes, dtype=torch.bool),
        r(B, c.max_slots, c.n_scene_features),
        torch.arange(c.max_slots)[None].repeat(B, 1) < 5,
        torch.randint(1, c.vocab_size, (B, c.max_words), generator=g),
        r(B, c.max_slots, c.n_slot_features),
        r(B, c.n_agent_features),
    )


def test_instruction_ids_keep_every_word():
    """Two tasks the old 31-byte tokenizer merged get different ids; None gives padding only."""
    from models.tokenpolicy.features import instruction_ids

    a = instruction_ids("touch the green cube, then the red cube")
    b = instruction_ids("touch the green cube, then the blue cube")
    assert (a != b).any() and (a > 1).sum() == 8
    assert not instruction_ids(None).any()
    assert instruction_ids("touch the magenta cube")[2] == 1  # out of vocabulary


@pytest.mark.parametrize("latents", [False, True])
def test_plan_cannot_see_the_arm(latents):
    """The copycat guard: the plan heads' outputs (and with latent actions the demo's latent-action sequence) do
    not change when the arm's state and history change; the stage and the chunk (and the agent's next latent
    action) do."""
    from models.tokenpolicy.model import TokenViVLA

    c, x = _inputs(latent_actions=latents)
    torch.manual_seed(0)
    m = TokenViVLA(c).eval()
    with torch.no_grad():
        a = m(x)
        x.slots = x.slots + torch.randn_like(x.slots)
        x.agent = x.agent + torch.randn_like(x.agent)
        b = m(x)
    arm_free = ("prim", "obj", "goal") + (("demo_latents",) if latents else ())
    assert set(arm_free) <= set(a) and (("agent_latent" in a) == latents)
    for k in arm_free:
        torch.testing.assert_close(a[k], b[k])
    assert not torch.allclose(a["chunk"], b["chunk"]) and not torch.allclose(a["stage"], b["stage"])
    if latents:
        assert a["demo_latents"].shape == (3, c.demo_latent_windows, c.latent_codebook)
        assert not torch.allclose(a["agent_latent"], b["agent_latent"])
    # the pointers never point at a padded slot
    assert (a["obj"].softmax(-1)[..., 5:] < 1e-6).all()


def test_plan_parameters_are_exactly_what_the_plan_uses():
    """``plan_parameters`` (frozen by a train_plan=False round) holds every parameter that ``encode_plan`` reaches
    and none that it does not."""
    from models.tokenpolicy.model import TokenViVLA

    c, x = _inputs()
    m = TokenViVLA(c)
    plan = m.encode_plan(x)
    sum(v.float().sum() for k, v in plan.items() if k != "memory_pad").backward()
    names = {id(p): n for n, p in m.named_parameters()}
    ids = {id(p) for p in m.plan_parameters()}
    used = {id(p) for p in m.parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert used <= ids, sorted(names[i] for i in used - ids)
    unused = sorted(names[i] for i in ids - used)  # keyframe tokens are off in this config
    assert all(n.startswith("key_") for n in unused) and (unused == []) == c.keyframe_tokens, unused
    assert len(ids) < len(list(m.parameters()))


@pytest.mark.parametrize("latents", [False, True])
def test_checkpoint_golden_round_trip(tmp_path, latents):
    from models.checkpoint import save_checkpoint
    from models.tokenpolicy.io import KIND, checkpoint_kind, load_token_policy
    from models.tokenpolicy.model import TokenViVLA

    c, x = _inputs(latent_actions=latents)
    torch.manual_seed(1)
    m = TokenViVLA(c).eval()
    save_checkpoint(tmp_path / "tp", m.state_dict(), c.to_dict(), {"kind": KIND})
    assert checkpoint_kind(tmp_path / "tp") == KIND
    m2, meta = load_token_policy(tmp_path / "tp")
    with torch.no_grad():
        a, b = m(x), m2(x)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    assert not list(tmp_path.glob("tp/*.pt")) and not list(tmp_path.glob("tp/*.pkl"))


def test_hard_roles_are_the_plans_argmax_as_teacher_forcing_shows_it():
    """``hard_roles`` turns the plan heads' logits into the one-hot roles of its argmax plan (a touch step has no
    goal, a 'none' step neither object nor goal), exactly what ``one_hot_roles`` gives for those ids under teacher
    forcing. Read that way, the chunk's goal geometry is the argmax slot's own position; the softmax roles blend in
    a second slot. A bad ``pointers`` value is refused before anything loads."""
    from models.tokenpolicy.model import TokenViVLA, hard_roles, one_hot_roles
    from vivla_ros.core.token_policy import TokenPolicy

    c, x = _inputs(B=1)
    S, P = c.max_slots, c.max_steps
    torch.manual_seed(0)
    m = TokenViVLA(c).eval()
    with torch.no_grad():
        plan = m.encode_plan(x)
    prim = torch.full((1, P, c.n_primitives), -9.0)
    prim[0, 0, 1] = prim[0, 1, 4] = 9.0  # touch, then place, then none
    prim[0, 2:, 0] = 9.0
    obj = torch.full((1, P, S), -9.0)
    obj[0, :, 3] = 9.0
    goal = torch.full((1, P, S), -9.0)
    goal[0, :, 1], goal[0, :, 4] = 2.0, 0.0  # softmax ~0.88 on slot 1, ~0.12 on slot 4
    plan.update(prim=prim, obj=obj, goal=goal)
    hard = hard_roles(plan)
    ids = torch.tensor([[3, 3] + [-1] * (P - 2)]), torch.tensor([[-1, 1] + [-1] * (P - 2)])
    true = one_hot_roles(prim.argmax(-1), ids[0], ids[1], c.n_primitives, S)
    for k in ("prim", "obj", "goal"):
        torch.testing.assert_close(hard[k], true[k])
    assert hard["goal"][0, 0].sum() == 0 and hard["obj"][0, 2].sum() == 0 and hard["goal"][0, 1, 1] == 1

    seen = []
    hook = m.chunk_head.register_forward_pre_hook(lambda mod, inp: seen.append(inp[0].detach().clone()))
    stage = torch.zeros(1, P + 1)
    stage[0, 1] = 1.0  # doing the place step
    with torch.no_grad():
        m.decode_action(x, plan, hard, stage)
        m.decode_action(x, plan, None, stage)
    hook.remove()
    goal_rel = lambda inp: inp[0, c.d_model + 8 : c.d_model + 11]  # noqa: E731  (after obj_rel, contacts, disp)
    torch.testing.assert_close(goal_rel(seen[0]), x.slots[0, 1, 0:3])
    assert not torch.allclose(goal_rel(seen[1]), x.slots[0, 1, 0:3], atol=1e-3)
    with pytest.raises(ValueError, match="'argmax'"):
        TokenPolicy("no/such/checkpoint", pointers="argmax")


def test_push_frame_on_known_geometry_and_old_checkpoints_load_without_it():
    """The push frame of an object 10 cm ahead of the TCP in +x and a goal 20 cm further in +y: the unit vector
    (0, 1), distance 0.2, the TCP 10 cm off the line (across) and level with the object (along 0). A config saved
    before the field existed reads as push_frame=False, and the shipped checkpoint loads."""
    from models.tokenpolicy.config import TokenPolicyConfig
    from models.tokenpolicy.io import load_token_policy
    from models.tokenpolicy.model import push_frame
    from vivla_ros import constants as C

    obj = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    goal = torch.tensor([[0.1, 0.2, 0.0], [0.0, 0.3, 0.0]])
    f = push_frame(obj, goal)  # [2, 5]
    torch.testing.assert_close(f[0], torch.tensor([0.0, 1.0, 0.2, 0.0, 0.1]))
    torch.testing.assert_close(f[1], torch.tensor([0.0, 1.0, 0.2, -0.1, 0.0]))  # the TCP 10 cm behind the object
    old = {k: v for k, v in TokenPolicyConfig().to_dict().items() if k != "push_frame"}
    assert TokenPolicyConfig.from_dict(old).push_frame is False and TokenPolicyConfig().push_frame is True
    m, _ = load_token_policy(C.DEFAULT_POLICY_CHECKPOINT)
    assert isinstance(m.config.push_frame, bool)


def test_flow_settings_drift_names_each_changed_field_and_the_shipped_policy_has_none():
    """A checkpoint whose training flows were built with other FlowConfig settings is named field by field (nested
    ones with their path); the shipped policy matches today's FlowConfig (change the flow: retrain, or see it)."""
    import json
    from dataclasses import asdict

    from models.perception.config import FlowConfig
    from models.tokenpolicy.io import flow_settings_drift
    from vivla_ros import constants as C

    now = asdict(FlowConfig())
    trained = json.loads(json.dumps(now))
    trained["max_jump"] = now["max_jump"] + 0.05
    trained["tokens"]["tip_threshold"] = 0.5
    del trained["onset_to_pause"]
    drift = flow_settings_drift({"data_manifest": {"flow_config": trained}}, now)
    assert drift == [
        f"max_jump: trained {now['max_jump'] + 0.05!r}, now {now['max_jump']!r}",
        f"onset_to_pause: trained '<absent>', now {now['onset_to_pause']!r}",
        f"tokens.tip_threshold: trained 0.5, now {now['tokens']['tip_threshold']!r}",
    ]
    assert (
        flow_settings_drift({}, now) == [] and flow_settings_drift({"data_manifest": {"flow_config": now}}, now) == []
    )
    shipped = json.loads((C.DEFAULT_POLICY_CHECKPOINT / "config.json").read_text())["meta"]
    assert flow_settings_drift(shipped, now) == []


def test_configs_refuse_bad_values():
    from models.tokenpolicy.config import TokenPolicyConfig, TokenTrainConfig
    from models.tokenpolicy.features import MemoryConfig

    with pytest.raises(ValueError, match="d_model"):
        TokenPolicyConfig(d_model=66, n_heads=4)
    with pytest.raises(ValueError, match="p_drop_instruction.*1.5"):
        TokenTrainConfig(p_drop_instruction=1.5)
    with pytest.raises(ValueError, match="touch_radius"):
        MemoryConfig(touch_radius=0.0)


class _Obj:
    def __init__(self, p, lab, solid=True, area=0.01):
        self.p, self.lab, self.solid, self.area = np.asarray(p, float), np.asarray(lab, float), solid, area
        self.uv = np.asarray(p[:2], np.float32)

    def vector(self):
        return np.r_[
            self.uv, self.area, 0.1, 0.1, self.lab / [100, 128, 128], float(self.solid), self.p, 1.0, 0.0
        ].astype(np.float32)


class _Frame:
    def __init__(self, objs):
        self.objects = objs


def test_agent_memory_keeps_slots_through_occlusion_and_records_touches():
    from models.tokenpolicy.features import AgentMemory

    red, blue = _Obj([0.5, 0.1, 0.02], [50, 70, 50]), _Obj([0.45, -0.1, 0.02], [35, 40, -75])
    m = AgentMemory()
    m.start(_Frame([red, blue]), [0.3, 0.0, 0.4], 0.0, 0.0)
    assert m.n == 2 and not m.touched.any()
    m.update(_Frame([_Obj([0.46, -0.1, 0.02], blue.lab)]))  # red occluded, blue moved 1 cm
    a = m.arrays()
    i_red = int(np.argmin(np.linalg.norm(a["slot_pos"][:2] - red.p, axis=1)))
    assert not a["slots"][i_red, 9] and np.allclose(a["slot_pos"][i_red], red.p)  # kept where it was
    m.observe_tcp([0.5, 0.1, 0.035], 0.0, 0.5)  # on top of red
    assert m.touched[i_red] and m.touching[i_red] and m.touched.sum() == 1
    m.observe_tcp([0.3, 0.0, 0.3], 0.0, 1.0)
    a = m.arrays()
    assert a["slots"][i_red, 5] == 1 and a["slots"][i_red, 4] == 0  # touched so far, not now
    assert a["agent"].shape == (17,) and not a["slots"][2:].any()


def test_agent_memory_reidentifies_a_far_slot_and_carries_a_held_one():
    """A slot lost while hidden and found far away (a drop) is re-identified by its colour; an object in the fingers
    (touching, gripper width of a held cube) that the camera cannot see moves with the TCP, and stays where it was
    let go; a closed empty gripper (a touch or a push) never holds anything."""
    from models.tokenpolicy.features import AgentMemory

    yellow, green = _Obj([0.40, -0.12, 0.02], [85, 0, 80]), _Obj([0.60, 0.08, 0.02], [55, -60, 50])
    m = AgentMemory()
    m.start(_Frame([yellow, green]), [0.3, 0.0, 0.4], 0.08, 0.0)
    iy = int(np.argmin(np.linalg.norm(m.p[:2] - yellow.p, axis=1)))
    m.observe_tcp([0.40, -0.12, 0.022], 0.04, 0.5)  # fingers closed on the yellow cube
    assert m.held[iy] and m.held.sum() == 1
    for k, tcp in enumerate(([0.40, -0.12, 0.12], [0.50, 0.0, 0.12], [0.55, 0.05, 0.12])):
        m.update(_Frame([green]))  # the cube is hidden by the gripper
        m.observe_tcp(tcp, 0.04, 1.0 + k)
        assert np.allclose(m.p[iy], np.asarray(tcp) + [0, 0, -0.002], atol=1e-9), (k, m.p[iy])
    m.observe_tcp([0.55, 0.05, 0.12], 0.08, 4.0)  # released in the air
    assert not m.held.any()
    m.observe_tcp([0.55, 0.05, 0.30], 0.08, 4.5)
    assert np.allclose(m.p[iy], [0.55, 0.05, 0.118])  # where it was let go, not with the TCP
    dropped = _Obj([0.70, 0.25, 0.02], yellow.lab)  # it fell and rolled far (> max_jump): found by its colour
    m.update(_Frame([dropped, green]))
    assert m.seen[iy] and np.allclose(m.p[iy], dropped.p)
    # a closed, empty gripper on top of an object (a touch) holds nothing
    m2 = AgentMemory()
    m2.start(_Frame([yellow, green]), [0.40, -0.12, 0.045], 0.0, 0.0)
    m2.observe_tcp([0.40, -0.12, 0.3], 0.0, 1.0)
    assert not m2.held.any() and np.allclose(m2.p[iy], yellow.p)


def test_dagger_labeler_finishes_pick_and_place_from_its_own_states():
    """The DAgger labeler relabels pick-and-place states: acting on its own labels in closed loop (every 0.1 s
    a fresh label from the state it reached, including a drop in mid-carry) it solves the task in sim."""
    from sim_bridge.sim import FrankaSim
    from sim_bridge.tasks import get_task, sample_scene, tasks_in
    from vivla_ros.learning.bounds import BoundPrediction
    from vivla_ros.learning.rollout import RolloutConfig, run_episode
    from vivla_ros.learning.token_data import ExpertLabeler

    class Labeler:
        def __init__(self, drop_at):
            self.drop_at, self.n, self.dropped = drop_at, 0, False

        def begin_episode(self, sim, task):
            self.lab, self.sim, self.task = ExpertLabeler(sim, task), sim, task

        def predict_chunk(self, demo, obs, instruction=None, demo_key=None):
            rows = self.lab(obs)
            self.n += 1
            if self.sim.tracker.stage == 1 and not self.dropped and self.n >= self.drop_at:  # open the fingers
                rows = rows.copy()
                rows[:, 7] = 0.04
                self.dropped = True
            return BoundPrediction(rows, 0.0)

    seed = 1000
    name = next(n for n in tasks_in(sample_scene(seed), split="seen") if get_task(n).template == "pick_place")
    task = get_task(name)
    sim = FrankaSim(task, seed)
    for drop_at in (10**6, 0):
        pol = Labeler(drop_at)
        r = run_episode(pol, task, seed, None, None, sim=sim, config=RolloutConfig(image_size=32, max_steps=400))
        assert r.success and r.rejected == 0, (name, drop_at, r.progress, r.last_rejection)
        assert pol.dropped == (drop_at == 0)


@pytest.fixture(scope="module")
def token_shard(tmp_path_factory):
    """One real datagen shard: two seeds, the expert in sim, demos by other embodiments."""
    from vivla_ros.learning.token_data import generate_shard, load_dataset

    root = tmp_path_factory.mktemp("tokens")
    st = generate_shard(0, 1, 424242, root)
    assert st["episodes"] >= 1 and st["samples"] > 5
    return root, load_dataset(root)


@pytest.mark.parametrize("preset", ["shipped", "smoke"])
def test_dagger_rounds_cover_every_family_the_labeler_labels(preset):
    """Every data recipe's DAgger round draws touch, push and pick-and-place tasks, every template a known one (a
    round of touches and pushes only left the recipe's policy placing 9/30 against 22/30); the smoke recipe draws
    as the shipped one does, so a smoke run goes through the same labelling paths."""
    from sim_bridge.tasks import TASKS
    from vivla_ros.learning.token_cli import DATA_PRESETS

    tpls = DATA_PRESETS[preset]["dagger_templates"]
    known = {t.template for t in TASKS.values()}
    assert set(tpls) <= known, set(tpls) - known
    assert {"pick_place", "push"} <= set(tpls) and {"touch2", "touch3"} & set(tpls)


def test_datagen_labels_are_consistent(token_shard):
    """Every episode's plan labels point at slots whose sim names are the task's objects; chunk targets are
    relative displacements of a few cm per 0.1 s; the stage never runs past the task's steps."""
    from sim_bridge.tasks import get_task

    _, d = token_shard
    for e, m in enumerate(d["meta"]):
        task = get_task(m["task"])
        objs = [s.objects()[0] for s in task.steps]
        for s, name in enumerate(objs[:3]):
            assert m["slot_names"][d["ep_obj"][e, s]] == name, (m, d["ep_obj"][e])
        assert (d["stage"][d["episode"] == e] <= len(task.steps)).all()
    step = np.linalg.norm(np.diff(d["chunk"][..., :3], axis=1), axis=-1)
    assert step.max() < 0.08 and d["demo_track_mask"].any(1).all()


def test_dataset_without_plan_pairs_builds(token_shard):
    """A dataset in which no scene holds every object of any demo's task (a smoke run on a barely trained
    segmenter) has no plan-only pairs: it builds with none (empty labels) instead of failing to stack them."""
    import copy

    from vivla_ros.learning.token_data import MAX_STEPS
    from vivla_ros.learning.token_train import TokenDataset

    _, d = token_shard
    d = {**d, "meta": copy.deepcopy(d["meta"])}
    for m in d["meta"]:
        m["slot_names"] = [None] * len(m["slot_names"])
    ds = TokenDataset(d, 0.0, 0)
    assert len(ds.pairs) == 0 and ds.train_pairs is None
    assert all(lab.shape == (0, MAX_STEPS) for lab in ds.pair_labels)
    assert len(ds.train_idx) == len(d["episode"])


def test_training_steps_lower_the_loss_and_save(token_shard, tmp_path):
    from dataclasses import replace

    from models.tokenpolicy.config import TRAIN_PRESETS
    from models.tokenpolicy.io import load_token_policy
    from vivla_ros.learning.token_train import train_token_policy

    root, _ = token_shard
    meta = train_token_policy(
        root, tmp_path / "tp", replace(TRAIN_PRESETS["smoke"], steps=60, val_fraction=0.0), progress=False
    )
    first, last = meta["curve"][0]["loss"], meta["curve"][-1]["loss"]
    assert last < first, meta["curve"]
    load_token_policy(tmp_path / "tp")

    # a fine-tuning round starts from those weights (its first loss is near the end of the first run's, far below
    # a fresh start's) and records where it started
    ft = train_token_policy(
        root,
        tmp_path / "ft",
        replace(TRAIN_PRESETS["smoke"], steps=5, val_fraction=0.0, lr=1e-6),
        progress=False,
        init=tmp_path / "tp",
    )
    assert ft["init"] == str(tmp_path / "tp") and ft["init_git_revision"] == meta.get("git_revision")
    assert ft["curve"][0]["loss"] < 0.5 * (first + last), (ft["curve"][0], first, last)
    # train_plan=False: the plan side keeps the init's weights, the arm side learns
    arm = train_token_policy(
        root,
        tmp_path / "arm",
        replace(TRAIN_PRESETS["smoke"], steps=5, val_fraction=0.0, train_plan=False),
        progress=False,
        init=tmp_path / "tp",
    )
    a, _ = load_token_policy(tmp_path / "tp")
    b, _ = load_token_policy(tmp_path / "arm")
    assert arm["train"]["train_plan"] is False
    assert all(torch.equal(p, q) for p, q in zip(a.plan_parameters(), b.plan_parameters()))
    assert not all(torch.equal(p, q) for p, q in zip(a.chunk_head.parameters(), b.chunk_head.parameters()))
    with pytest.raises(ValueError, match="needs init"):
        train_token_policy(root, tmp_path / "y", replace(TRAIN_PRESETS["smoke"], train_plan=False), progress=False)
    with pytest.raises(ValueError, match="either init or model_cfg"):
        from models.tokenpolicy.config import TokenPolicyConfig

        train_token_policy(
            root, tmp_path / "x", TRAIN_PRESETS["smoke"], TokenPolicyConfig(), progress=False, init=tmp_path / "tp"
        )


def test_runtime_policy_clamps_and_solves_ik(tmp_path):
    """A (random) token policy on a real sim frame: the joint chunk is finite, its FK lies inside the workspace
    box above the table floor, and it carries a plan and a stage."""
    from models.checkpoint import save_checkpoint
    from models.tokenpolicy.config import TokenPolicyConfig
    from models.tokenpolicy.io import KIND
    from models.tokenpolicy.model import TokenViVLA
    from sim_bridge.sim import FrankaSim
    from vivla_ros.learning.rollout import observation
    from vivla_ros.core.safety import SafetyConfig
    from vivla_ros.core.token_policy import TokenPolicy

    torch.manual_seed(3)
    m = TokenViVLA(TokenPolicyConfig())
    with torch.no_grad():
        m.chunk_head[-1].bias[:] = torch.tensor([0.0, 0.0, -40.0, 0.5]).repeat(8)  # push every target far down
    save_checkpoint(tmp_path / "tp", m.state_dict(), m.config.to_dict(), {"kind": KIND})
    pol = TokenPolicy(tmp_path / "tp")
    sim = FrankaSim("touch_red_then_blue", 1_000_000_123)
    instr = "touch the red cube, then the blue cube"
    try:
        obs = observation(sim, 128, depth=True)
        pred = pol.predict_chunk(None, obs, instr)
        # the plan encoding is cached for the episode: a later call gives what a full forward pass gives
        sim.step(200)
        obs2 = observation(sim, 128, depth=True)
        cached = pol.predict_chunk(None, obs2, instr)
        assert pol._plan_cache is not None
        pol._plan_cache = None
        fresh = pol.predict_chunk(None, obs2, instr)
        assert np.allclose(cached.ee_chunk, fresh.ee_chunk, atol=1e-6) and cached.plan_text == fresh.plan_text
        n_slots = pol.memory.n
        pol.reset_episode()
        assert pol._plan_cache is None
    finally:
        sim.close()
    assert pred.chunk.shape == (8, 8) and np.isfinite(pred.chunk).all()
    floor = SafetyConfig().z_floor
    z = np.array([pol.kin.position(r[:7])[2] for r in pred.chunk])
    assert (z > floor).all() and pred.clamped_m > 0.1, (z, pred.clamped_m)
    assert n_slots >= 4 and isinstance(pred.plan_text, str) and 0 <= pred.stage <= 3


@pytest.mark.slow
@pytest.mark.parametrize("latent", [False, True])
def test_train_shipped_smoke(tmp_path, latent):
    """`vivla train shipped --smoke` (with the flow LAT; ``--no-latent``: round 5's recipe, without): segmenter,
    token datagen with it, token policy; every checkpoint loads and records its provenance, and a second run with
    the same seed writes the same weights and shards bit for bit."""
    import json
    import subprocess
    import sys

    from safetensors.numpy import load_file

    def train(out):
        r = subprocess.run(
            [sys.executable, "-m", "vivla_ros.cli", "train", "shipped", "--smoke", "--out", str(out), "--no-progress"]
            + ([] if latent else ["--no-latent"]),
            capture_output=True,
            text=True,
            timeout=1500,
        )
        assert r.returncode == 0, r.stderr[-3000:]

    out, again = tmp_path / "shipped", tmp_path / "again"
    train(out)
    summary = json.loads((out / "shipped.json").read_text())
    assert summary["recipe"] == ("smoke" if latent else "smoke_round5") and summary["total_wall_s"] > 0
    from models.tokenpolicy.io import load_token_policy
    from vivla_ros.core.token_policy import TokenPolicy

    model, meta = load_token_policy(out / "token_policy")
    assert model.config.latent_actions == latent
    assert (out / "data" / "tokens" / "flow_lat" / "model.safetensors").is_file() == latent
    assert meta["git_revision"] and meta["command"].startswith("vivla") and meta["segmenter"] == "../segmenter"
    pol = TokenPolicy(out / "token_policy")
    assert pol.perception.meta["preset"] == "smoke"

    train(again)
    for folder in ("segmenter", "data/tokens/warmup_policy", "token_policy") + (("data/tokens/flow_lat",) * latent):
        rel = f"{folder}/model.safetensors"
        a, b = load_file(out / rel), load_file(again / rel)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), f"{rel} differs between runs"
    shards = sorted(p.name for p in (out / "data" / "tokens").glob("shard_*.npz"))
    assert shards and shards == sorted(p.name for p in (again / "data" / "tokens").glob("shard_*.npz"))
    for name in shards:
        a, b = np.load(out / "data" / "tokens" / name), np.load(again / "data" / "tokens" / name)
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files), f"{name} differs between runs"


def test_train_cli_refuses_bad_fine_tuning_arguments(tmp_path, capsys):
    """`vivla train token-policy`: an unknown training preset, an --init that is not a token-policy checkpoint
    and --no-datagen without shards are refused with exit code 2 and a message, before any work starts."""
    import argparse

    from vivla_ros.learning import token_cli

    p = argparse.ArgumentParser()
    token_cli.add_arguments(p)
    assert token_cli.main(p.parse_args(["--out", str(tmp_path / "o"), "--train-preset", "magic"])) == 2
    assert "unknown --train-preset 'magic'" in capsys.readouterr().err
    assert token_cli.main(p.parse_args(["--out", str(tmp_path / "o"), "--init", str(tmp_path)])) == 2
    assert "is not a token-policy checkpoint" in capsys.readouterr().err
    assert (
        token_cli.main(p.parse_args(["--out", str(tmp_path / "o"), "--no-datagen", "--data", str(tmp_path / "none")]))
        == 2
    )
    assert "--no-datagen needs --data" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------------- latent actions


def _flow(T=25, n=2):
    """A flow whose tip moves +0.01 in u per frame, object 0 is pushed +0.02 in v per frame from frame 13 on (in
    contact from frame 13), object 1 stays put."""
    from types import SimpleNamespace

    t = np.arange(T, dtype=np.float32)
    eff = np.stack([0.2 + 0.01 * t, np.full(T, 0.5, np.float32)], 1)
    obj = np.zeros((T, n, 2), np.float32)
    obj[:, 0] = [0.4, 0.5]
    obj[13:, 0, 1] += 0.02 * (t[13:] - 13)
    obj[:, 1] = [0.7, 0.3]
    contacts = np.zeros((T, n), bool)
    contacts[13:, 0] = True
    tracks = [SimpleNamespace(lab=np.array([50.0, 60.0, 40.0]), solid=True) for _ in range(n)]
    return SimpleNamespace(n_frames=T, effector_track=eff, object_tracks=obj, contacts=contacts, tracks=tracks)


def _displacements(mot):
    """The tip's and every slot's displacement of LAT motions [..., MOT] (without the contact flags)."""
    from models.lat.flow_lat import OBJ_MOT

    keep = [0, 1] + [2 + i * OBJ_MOT + j for i in range((mot.shape[-1] - 2) // OBJ_MOT) for j in (0, 1)]
    return mot[..., keep]


def test_latent_transitions_of_a_known_flow():
    """The demo's windows (ViVLA's floor(T / H) latent actions) cover the video, the last one clipped; the agent's
    next transition at every frame runs to its given end; motions are the tracks' displacements."""
    from models.lat.flow_lat import OBJ_MOT, forward_transitions, window_transitions

    f = _flow()
    ctx, mot, mask = window_transitions(f, 10, 5, 6)
    assert mask.tolist() == [True, True, True, False, False] and ctx.shape == (5, 44) and mot.shape == (5, 20)
    np.testing.assert_allclose(mot[:3, 0], [0.1, 0.1, 0.04], atol=1e-6)  # tip du over (0,10), (10,20), (20,24)
    np.testing.assert_allclose(mot[:3, 2 + 1], [0.0, 0.14, 0.08], atol=1e-6)  # object 0's dv
    assert mot[0, 2 + 2] == 0.0 and mot[1, 2 + 2] == 1.0  # contact around the window's end (+-2 frames)
    assert (mot[:3, 2 + OBJ_MOT : 2 + OBJ_MOT + 2] == 0).all()  # object 1 never moves
    assert not mot[3:].any() and window_transitions(_flow(T=1), 10, 5, 6)[2].sum() == 0
    ends = np.minimum(np.arange(25) + 5, 24)
    c2, m2 = forward_transitions(f, ends, 6)
    np.testing.assert_allclose(m2[:, 0], 0.01 * (ends - np.arange(25)), atol=1e-6)
    assert not _displacements(m2[-1]).any() and m2[-1, 2 + 2] == 1.0  # nothing moves after the end; in contact
    with pytest.raises(ValueError, match="ends must be"):
        forward_transitions(f, np.arange(25) - 1, 6)


@pytest.fixture(scope="module")
def latent_shard(tmp_path_factory):
    """The token_shard's seed again, recorded with latent-action transitions."""
    from vivla_ros.learning.token_data import generate_shard, load_dataset

    root = tmp_path_factory.mktemp("tokens_lat")
    generate_shard(0, 1, 424242, root, latents=True)
    return root, load_dataset(root)


def test_latent_datagen_adds_transitions_and_changes_nothing_else(token_shard, latent_shard):
    """``latents=True`` adds the demo windows and the agent's transitions; every other array is the same bit for
    bit (the shipped recipe's shards do not move); the agent's last sample has nothing after it."""
    from vivla_ros.learning.token_data import LAT_DEMO_WINDOWS

    (_, d), (_, dl) = token_shard, latent_shard
    added = {"demo_lat_ctx", "demo_lat_mot", "demo_lat_mask", "lat_ctx", "lat_mot"}
    assert set(dl) - set(d) == added
    for k in d:
        if k != "meta":
            assert np.array_equal(d[k], dl[k]), k
    assert d["meta"] == dl["meta"]
    E, N = len(d["meta"]), len(d["episode"])
    assert dl["demo_lat_mask"].shape == (E, LAT_DEMO_WINDOWS) and dl["demo_lat_mask"][:, 0].all()
    assert dl["lat_ctx"].shape == (N, 44) and dl["lat_mot"].shape == (N, 20)
    last = np.r_[d["episode"][1:] != d["episode"][:-1], True]
    assert not _displacements(dl["lat_mot"][last]).any() and dl["lat_mot"][~last, :2].any()


def test_latent_stage_trains_lat_and_policy_decodes_its_codes(latent_shard, tmp_path):
    """The LAT trains on the demo windows + agent transitions and saves safetensors + JSON; a policy with latent
    actions learns its codes beside plan, stage and chunk; without the LAT it is refused; at run time its
    prediction carries the agent's next latent action and the demo's sequence."""
    from dataclasses import replace

    from models.lat.flow_lat import FlowLATConfig
    from models.tokenpolicy.config import TRAIN_PRESETS, TokenPolicyConfig
    from vivla_ros.learning.token_lat import AGENT_ID, lat_transitions, latent_targets, load_lat, train_lat
    from vivla_ros.learning.token_train import train_token_policy

    root, d = latent_shard
    ctx, mot, emb = lat_transitions(d)
    assert len(ctx) == d["demo_lat_mask"].sum() + len(d["episode"]) and (emb == AGENT_ID).sum() == len(d["episode"])
    lat_meta = train_lat(d, tmp_path / "lat", FlowLATConfig(steps=30, batch_size=32))
    assert lat_meta["kind"] == "flow_lat" and lat_meta["codes_used"] >= 1
    assert not list(tmp_path.glob("lat/*.pt")) and not list(tmp_path.glob("lat/*.pkl"))
    lat, _ = load_lat(tmp_path / "lat")
    demo, agent = latent_targets(lat, d)
    assert ((demo >= 0) == d["demo_lat_mask"]).all() and agent.shape == (len(d["episode"]),)
    assert ((agent >= 0) & (agent < 16)).all()

    cfg = replace(TRAIN_PRESETS["smoke"], steps=30, val_fraction=0.0)
    mcfg = TokenPolicyConfig(latent_actions=True)
    with pytest.raises(ValueError, match="needs lat"):
        train_token_policy(root, tmp_path / "x", cfg, mcfg, progress=False)
    meta = train_token_policy(root, tmp_path / "tp", cfg, mcfg, progress=False, lat=tmp_path / "lat")
    assert meta["lat"] == str(tmp_path / "lat")
    first, last = meta["curve"][0], meta["curve"][-1]
    assert last["latent_loss"] < first["latent_loss"], meta["curve"]

    from sim_bridge.sim import FrankaSim
    from vivla_ros.core.token_policy import TokenPolicy
    from vivla_ros.learning.rollout import observation

    from models.perception.flow import build_flow

    pol = TokenPolicy(tmp_path / "tp")
    sim = FrankaSim("touch_red_then_blue", 1_000_000_123)
    try:
        demo = build_flow(pol.perception, np.stack([sim.render() for _ in range(3)]), 10.0)
        pred = pol.predict_chunk(demo, observation(sim, 128, depth=True), None)
        blind = pol.predict_chunk(None, observation(sim, 128, depth=True), "touch the red cube, then the blue cube")
    finally:
        sim.close()
    assert pred.agent_latents.shape == (1,) and 0 <= int(pred.agent_latents[0]) < 16
    assert pred.demo_latents.shape == (mcfg.demo_latent_windows,) and blind.demo_latents is None
