"""The embodiment registry: lookups, action-space vectors, custom agents, their ids, definitions and files,
errors."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import run_main

from ucap.core.embodiments import (
    NUM_PRIMITIVES,
    PRIMITIVES,
    USER_IDS,
    get_embodiment,
    load_embodiments,
    parse_agents,
    primitive,
    register_definitions,
    register_embodiment,
    user_embodiments,
    user_id,
)
from ucap.core.errors import UcapError
from ucap.world.envs import make_env

CRAB = ["left_move_no_turn", "right_move_no_turn", "forward", "done"]  # the example


def test_primitive_table():
    assert NUM_PRIMITIVES == 19
    assert [p.id for p in PRIMITIVES] == list(range(19))
    assert primitive("turn_around").id == 13 and primitive(18).name == "backward"


def test_agents_by_name_or_id():
    names = ["standard", "no_left", "no_right", "diagonal", "wsad", "dir8", "left_right", "all_diagonal", "all"]
    for i, name in enumerate(names):
        assert get_embodiment(i) is get_embodiment(name) is get_embodiment(str(i))
    assert get_embodiment("union").id == 8
    assert [e.id for e in parse_agents("all")] == list(range(8))
    assert [e.name for e in parse_agents("wsad,7")] == ["wsad", "all_diagonal"]


def test_action_vector():
    vec = get_embodiment("dir8").action_vector()
    assert vec.shape == (19,) and vec.dtype == np.float32
    assert set(np.flatnonzero(vec)) == {17, 18, 16, 2, 14, 15, 8, 7, 1, 3, 4, 5, 6}
    assert get_embodiment("all").action_vector().sum() == 19


def test_navigation_actions_give_example_lengths():
    # REFERENCE.md: example trajectories have 1 + (#moves and turns) frames: 4, 3, 3, 6, 5, 10, 4, 7.
    lengths = [1 + len(get_embodiment(i).navigation_actions) for i in range(8)]
    assert lengths == [4, 3, 3, 6, 5, 10, 4, 7]


def test_custom_embodiment_end_to_end(fresh_registry):
    emb = register_embodiment("test_crab", ["left_move_no_turn", "right_move_no_turn", "right", "toggle"])
    assert emb.id == user_id("test_crab") and emb.id in USER_IDS
    assert emb.action_vector().sum() == 4
    env = make_env("goto", "test_crab")
    env.reset(seed=0)
    before = (env.agent_pos, env.agent_dir)
    _, _, _, _, info = env.step(2)  # forward is not a crab move
    assert not info["legal"] and (env.agent_pos, env.agent_dir) == before
    # Registering the same definition again is harmless; a different one under the same name is not.
    assert register_embodiment("test_crab", [16, 17, 1, 5]) is emb
    with pytest.raises(UcapError, match="'test_crab' is already defined as left_move_no_turn,right_move_no_turn,"
                                        "right,toggle"):
        register_embodiment("test_crab", [16, 17])


@pytest.mark.parametrize("actions,message", [(["teleport"], "unknown primitive"), ([42], "unknown primitive"),
                                             ([], "at least one"), ([1, 1], "twice")])
def test_bad_custom_embodiments(fresh_registry, actions, message):
    with pytest.raises(UcapError, match=message):
        register_embodiment("test_bad", actions)


def test_bad_names_and_ids(fresh_registry):
    with pytest.raises(UcapError, match="invalid embodiment name '12'"):
        register_embodiment("12", [1])
    with pytest.raises(UcapError, match="taken"):
        register_embodiment("test_clash", [1], id=0)
    with pytest.raises(UcapError, match="unknown agent id"):
        get_embodiment(99)


def test_a_new_agents_id_comes_from_its_name(fresh_registry):
    """Datasets store agent ids: the same name gets the same id in any order, process or session."""
    first = [register_embodiment(n, ["forward"]).id for n in ("test_a", "test_b")]
    fresh_registry()
    assert [register_embodiment(n, ["forward"]).id for n in ("test_b", "test_a")] == first[::-1]
    assert user_id("crab") == 230979434360656066  # a stored id must never change: this pins the hash
    assert all(e.id in USER_IDS for e in map(get_embodiment, ("test_a", "test_b")))


def _random_names(count: int, seed: int) -> list[str]:
    rng = np.random.default_rng(seed)
    letters = np.array(list("abcdefghijklmnopqrstuvwxyz_"))
    return sorted({"u" + "".join(rng.choice(letters, size=rng.integers(1, 12))) for _ in range(count * 2)})[:count]


def test_a_thousand_user_agents_register_without_a_clash(fresh_registry):
    """23 slots made two of three names clash; a 60-bit hash of the name keeps any number apart, the same
    ids in a spawned process as here."""
    names = _random_names(1000, seed=36)
    ids = [register_embodiment(n, ["forward", "right"]).id for n in names]
    assert len(set(ids)) == 1000 and all(i in USER_IDS for i in ids)
    spawned = subprocess.run([sys.executable, "-c", "import sys; from ucap.core.embodiments import user_id; "
                              "print(*[user_id(n) for n in sys.argv[1:]])", *names[:50]],
                             capture_output=True, text=True, check=True)
    assert [int(i) for i in spawned.stdout.split()] == ids[:50]


def test_an_agent_recorded_with_an_older_small_id_keeps_it(fresh_registry):
    """Datasets and checkpoints of the 23-slot scheme recorded their agents' ids: those stay theirs."""
    register_definitions([{"id": 18, "name": "crab", "actions": [2, 1]}])
    assert get_embodiment("crab").id == 18 and register_embodiment("crab", ["forward", "right"]).id == 18


def test_definitions_on_the_command_line(fresh_registry):
    agents = parse_agents("standard,crab=" + ",".join(CRAB) + ",wsad,7")
    assert [e.name for e in agents] == ["standard", "crab", "wsad", "all_diagonal"]
    assert agents[1].actions == (16, 17, 2, 6) and get_embodiment("crab") is agents[1]
    assert get_embodiment("crab=" + ",".join(CRAB)) is agents[1]  # the same definition again: the same agent
    assert user_embodiments() == [agents[1].to_dict()]


@pytest.mark.parametrize("spec,message", [
    ("crab=", "needs at least one action"),
    ("=forward", "invalid embodiment name ''"),
    ("crab/2=forward", "invalid embodiment name"),
    ("forward=left", "not a primitive action's name"),
    ("crab=teleport", "unknown primitive action 'teleport'; known: left, right, forward"),
    ("crab=forward,forward", "twice"),
    ("crab", "or define one: NAME=PRIMITIVE"),
])
def test_malformed_definitions(fresh_registry, spec, message):
    with pytest.raises(UcapError, match=message):
        parse_agents(spec)


def test_conflicting_definitions(fresh_registry, monkeypatch):
    import ucap.core.embodiments

    crab = register_embodiment("crab", CRAB)
    with pytest.raises(UcapError, match="'crab' is already defined as left_move_no_turn"):
        get_embodiment("crab=forward,backward")  # the same name, other actions
    with monkeypatch.context() as patch:  # two names of one 60-bit hash: never seen, still one clear line
        patch.setattr(ucap.core.embodiments, "user_id", lambda name: crab.id)
        with pytest.raises(UcapError, match=f"id {crab.id} of 'twin' is taken by 'crab'; rename one"):
            register_embodiment("twin", ["forward"])  # another name, the same id
    with pytest.raises(UcapError, match="already defined"):
        register_definitions([{**crab.to_dict(), "id": crab.id + 1}])  # a table where crab has another id
    register_definitions([crab.to_dict(), get_embodiment("wsad").to_dict()])  # what is known: a no-op


@pytest.mark.parametrize("suffix,text", [
    (".toml", 'crab = ["left_move_no_turn", "right_move_no_turn", "forward", "done"]\nhermit = ["left", 2]\n'),
    (".json", json.dumps({"crab": CRAB, "hermit": ["left", 2]})),
])
def test_embodiments_files(fresh_registry, tmp_path, suffix, text):
    path = tmp_path / f"agents{suffix}"
    path.write_text(text)
    crab, hermit = load_embodiments(path)
    assert (crab.name, crab.actions, hermit.actions) == ("crab", (16, 17, 2, 6), (0, 2))
    assert load_embodiments(path) == [crab, hermit]  # loading a file twice is harmless


@pytest.mark.parametrize("name,text,message", [
    ("agents.yaml", "crab: [forward]", "name it \\*.toml or \\*.json"),
    ("agents.toml", "crab = [forward", "is not valid TOML"),
    ("agents.json", "{crab: 1}", "is not valid JSON"),
    ("agents.toml", "[crab]\nmoves = ['forward']", "expected one entry per agent"),  # a table: actions, observation
    ("agents.toml", "[crab]\nactions = ['forward']\nobservation = 'xray'", "unknown observation 'xray'"),
    ("agents.json", '["crab"]', "expected one entry per agent"),
    ("agents.toml", "crab = ['teleport']", "agents.toml: unknown primitive action 'teleport'"),
    ("agents.toml", "missing", "cannot read embodiments file"),
])
def test_bad_embodiments_files(fresh_registry, tmp_path, name, text, message):
    path = tmp_path / name
    if text != "missing":
        path.write_text(text)
    with pytest.raises(UcapError, match=message):
        load_embodiments(path)


def test_every_command_takes_an_embodiments_file_by_flag_or_environment(fresh_registry, tmp_path, monkeypatch):
    path = tmp_path / "agents.toml"
    path.write_text(f"crab = {json.dumps(CRAB)}\n")
    expert = ["expert", "--level", "goto", "--agent", "crab", "--episodes", "2", "--json", "--quiet"]
    for args in (["--embodiments", path, *expert], [*expert, "--embodiments", path]):  # before or after the command
        fresh_registry()
        out = run_main(args)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["results"]["crab"]["episodes"] == 2
    fresh_registry()
    monkeypatch.setenv("UCAP_EMBODIMENTS", str(path))
    out = run_main(["agents", "--json"])
    assert out.returncode == 0 and json.loads(out.stdout)[-1]["name"] == "crab"
    monkeypatch.setenv("UCAP_EMBODIMENTS", str(tmp_path / "none.toml"))
    out = run_main(["agents"])
    assert out.returncode == 1 and out.stderr.startswith("ucap: error: cannot read embodiments file")


def test_a_new_agent_in_the_env(fresh_registry):
    """``info["action_mask"]`` and the no-op of an illegal action hold for a new agent (test_levels runs
    gymnasium's check_env on one)."""
    env = make_env("goto-distractor", "crab=" + ",".join(CRAB))
    _, info = env.reset(seed=0)
    expected = np.zeros(NUM_PRIMITIVES, dtype=np.int8)
    expected[[16, 17, 2, 6]] = 1
    assert np.array_equal(info["action_mask"], expected)
    before = (env.agent_pos, env.agent_dir)
    *_, info = env.step(0)  # left: not a crab action
    assert not info["legal"] and (env.agent_pos, env.agent_dir) == before
    assert np.array_equal(info["action_mask"], expected)


def test_a_user_agent_with_a_wide_id_trains_and_acts_with_the_union_policy(fresh_registry, tmp_path):
    """Its id is far past the policy's 32-row agent input: it takes a row of its own, which the saved
    policy gives it again in a process that never defined it."""
    import torch

    from ucap.data.generate import GenerationConfig, generate
    from ucap.data.store import open_dataset
    from ucap.models.il import AGENT_SLOTS, Policy, agent_row
    from ucap.train.il import ILTrainConfig, train_il

    torch.set_num_threads(1)
    crab = register_embodiment("crab", CRAB)
    data = generate(GenerationConfig("goto", "crab", 20, block_size=20), tmp_path / "crab.zarr", workers=1)
    assert open_dataset(data).agents.dtype == np.int64 and set(open_dataset(data).agents.tolist()) == {crab.id}
    run = train_il(ILTrainConfig(data=str(data), out=str(tmp_path / "il"), steps=2, batch_size=8, channels=8,
                                 encoder="hash", precision="fp32"), progress=False)
    fresh_registry()
    policy = Policy.load(run)
    assert get_embodiment("crab").id == crab.id
    assert agent_row(policy.net.config, crab.id) == AGENT_SLOTS - 1 and agent_row(policy.net.config, 5) == 5
    frame = make_env("goto", "crab").reset(seed=0)[0]
    assert policy.act(frame["image"][None], [frame["mission"]], "crab")[0] in crab.actions
