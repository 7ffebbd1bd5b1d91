#!/usr/bin/env python3
"""Record RWARE reference trajectories and one-step case files from rware==2.0.0.

Writes the formats `pfmarl replay` reads (src/reference/rware.rs):
`rware-trajectory/1` episode files and `"type": "case"` files, gzip with mtime 0,
so recording twice gives identical bytes.

    pip install rware==2.0.0            # pulls numpy, gymnasium, networkx
    python3 scripts/record_rware.py --out tests/fixtures/rware
    python3 scripts/record_rware.py --out /tmp/rfuzz --fuzz 200 --fuzz-seed 1
    python3 scripts/record_rware.py --pysets tests/data/cpython_set_orders.jsonl.gz
    python3 scripts/record_rware.py --obs-variants tests/data/rware_obs_variants.jsonl.gz

The policy mixes a scripted heuristic (fetch the nearest requested shelf, carry it
to the nearest goal, put it down on the nearest free shelf cell; BFS paths that
ignore other agents) with uniform random actions. It belongs to this recorder:
rware ships no heuristic. The actions are in every step line, so a replay never
needs to reproduce it.
"""
import argparse
import collections
import copy
import gzip
import io
import json
import os
import platform
import random
import sys

import gymnasium
import networkx as nx
import numpy as np
import rware
from rware.warehouse import Action, Direction, RewardType, Warehouse

# ----------------------------------------------------------------------------- state I/O


def rng_state(gen):
    s = gen.bit_generator.state
    return {
        "state": hex(s["state"]["state"]),
        "inc": hex(s["state"]["inc"]),
        "has_uint32": int(s["has_uint32"]),
        "uinteger": int(s["uinteger"]),
    }


def set_rng_state(gen, st):
    gen.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {"state": int(st["state"], 16), "inc": int(st["inc"], 16)},
        "has_uint32": st["has_uint32"],
        "uinteger": st["uinteger"],
    }


def dump_state(env):
    agents = []
    for a in env.agents:
        d = {
            "x": int(a.x),
            "y": int(a.y),
            "dir": a.dir.value,
            "carrying": None if a.carrying_shelf is None else a.carrying_shelf.id,
            "has_delivered": bool(a.has_delivered),
        }
        if env.msg_bits > 0:
            d["message"] = [int(b) for b in a.message]
        agents.append(d)
    return {
        "agents": agents,
        "shelves": [[int(s.x), int(s.y)] for s in env.shelfs],
        "request_queue": [s.id for s in env.request_queue],
        "cur_steps": int(env._cur_steps),
        "cur_inactive_steps": int(env._cur_inactive_steps),
        "rng": rng_state(env.np_random),
    }


def load_state(env, st):
    for a, d in zip(env.agents, st["agents"]):
        a.x, a.y, a.dir = d["x"], d["y"], Direction(d["dir"])
        a.carrying_shelf = None if d["carrying"] is None else env.shelfs[d["carrying"] - 1]
        a.has_delivered = d["has_delivered"]
        if env.msg_bits > 0:
            a.message[:] = d["message"]
    for s, (x, y) in zip(env.shelfs, st["shelves"]):
        s.x, s.y = x, y
    env.request_queue = [env.shelfs[i - 1] for i in st["request_queue"]]
    env._cur_steps = st["cur_steps"]
    env._cur_inactive_steps = st["cur_inactive_steps"]
    set_rng_state(env.np_random, st["rng"])
    env._recalc_grid()


def num(v):
    f = float(v)
    return int(f) if f == int(f) else f


def obs_json(obs):
    return [[num(v) for v in o] for o in obs]


def layout_json(env):
    h, w = env.grid_size
    return {
        "grid_height": h,
        "grid_width": w,
        "n_shelves": len(env.shelfs),
        "shelf_home": [[int(s.x), int(s.y)] for s in env.shelfs],
        "goals": [[int(x), int(y)] for x, y in env.goals],
        "highways": ["".join(str(int(env.highways[y, x])) for x in range(w)) for y in range(h)],
    }


LEGEND = {
    "directions": ["UP", "DOWN", "LEFT", "RIGHT"],
    "actions": ["NOOP", "FORWARD", "LEFT", "RIGHT", "TOGGLE_LOAD"],
    "coordinates": "x = column (0 = left), y = row (0 = top); UP is y-1",
    "ids": "agent and shelf ids are 1-based; list index = id - 1",
}


def make_env(config):
    kw = dict(config)
    kw["reward_type"] = RewardType[kw["reward_type"]]
    return Warehouse(**kw)


# ----------------------------------------------------------------------------- deliveries


def deliveries_of(env, queue_before, rng_before):
    """Replays the delivery pass (RWARE §8.4) from the pre-step queue and RNG."""
    gen = copy.deepcopy(rng_before)
    queue = list(queue_before)
    out = []
    for gx, gy in env.goals:
        sid = env.grid[1, gy, gx]
        if not sid or env.shelfs[sid - 1] not in queue:
            continue
        shelf = env.shelfs[sid - 1]
        candidates = [s for s in env.shelfs if s not in queue]
        new = gen.choice(candidates)
        idx = queue.index(shelf)
        queue[idx] = new
        out.append({
            "goal": [int(gx), int(gy)],
            "shelf": shelf.id,
            "agent": int(env.grid[0, gy, gx]),
            "queue_index": idx,
            "new_request": new.id,
        })
    assert [s.id for s in queue] == [s.id for s in env.request_queue], "delivery replay: queue"
    assert rng_state(gen) == rng_state(env.np_random), "delivery replay: rng"
    return out


def do_step(env, actions):
    """One env step, returning the fields a step line / case line compares."""
    queue_before = list(env.request_queue)
    rng_before = copy.deepcopy(env.np_random)
    obs, rewards, done, truncated, _ = env.step(actions)
    return {
        "effective_actions": [a.req_action.value for a in env.agents],
        "rewards": [float(r) for r in rewards],
        "obs": obs_json(obs),
        "done": bool(done),
        "truncated": bool(truncated),
        "deliveries": deliveries_of(env, queue_before, rng_before),
        "state_after": dump_state(env),
    }


# ----------------------------------------------------------------------------- policy

DIRS = [(0, -1), (0, 1), (-1, 0), (1, 0)]  # UP, DOWN, LEFT, RIGHT as (dx, dy)
CLOCKWISE = {0: 3, 3: 1, 1: 2, 2: 0}


def bfs(env, src, loaded):
    h, w = env.grid_size
    dist = {src: 0}
    q = collections.deque([src])
    while q:
        c = q.popleft()
        for dx, dy in DIRS:
            n = (c[0] + dx, c[1] + dy)
            if 0 <= n[0] < w and 0 <= n[1] < h and n not in dist:
                if loaded and env.grid[1, n[1], n[0]]:
                    continue
                dist[n] = dist[c] + 1
                q.append(n)
    return dist


def heuristic_action(env, agent, rng):
    here = (agent.x, agent.y)
    loaded = agent.carrying_shelf is not None
    if not loaded:
        carried = {a.carrying_shelf.id for a in env.agents if a.carrying_shelf is not None}
        targets = [(s.x, s.y) for s in env.request_queue if s.id not in carried]
    elif agent.carrying_shelf in env.request_queue:
        targets = [tuple(g) for g in env.goals]
    else:
        h, w = env.grid_size
        targets = [(x, y) for y in range(h) for x in range(w)
                   if not env.highways[y, x] and (not env.grid[1, y, x] or (x, y) == here)]
    if here in targets:
        return Action.TOGGLE_LOAD.value if targets is not None and (not loaded or not env.highways[here[1], here[0]]) else Action.NOOP.value
    dist = bfs(env, here, loaded)
    reach = [t for t in targets if t in dist]
    if not reach:
        return int(rng.integers(5))
    target = min(reach, key=lambda t: dist[t])
    back = bfs(env, target, loaded)
    best = [d for d, (dx, dy) in enumerate(DIRS)
            if (here[0] + dx, here[1] + dy) in back and back[(here[0] + dx, here[1] + dy)] < back.get(here, 10**9)]
    if not best:
        return int(rng.integers(5))
    facing = agent.dir.value
    if facing in best:
        return Action.FORWARD.value
    want = best[int(rng.integers(len(best)))]
    if CLOCKWISE[facing] == want:
        return Action.RIGHT.value
    if CLOCKWISE[want] == facing:
        return Action.LEFT.value
    return int(rng.choice([Action.LEFT.value, Action.RIGHT.value]))


def policy_actions(env, rng, heuristic_prob):
    acts = []
    for agent in env.agents:
        a = heuristic_action(env, agent, rng) if rng.random() < heuristic_prob else int(rng.integers(5))
        if env.msg_bits > 0:
            acts.append([a] + [int(b) for b in rng.integers(2, size=env.msg_bits)])
        else:
            acts.append(a)
    return acts


# ----------------------------------------------------------------------------- files


def versions():
    import importlib.metadata as md
    return {
        "rware": md.version("rware"),
        "numpy": np.__version__,
        "networkx": nx.__version__,
        "gymnasium": gymnasium.__version__,
        "python": platform.python_version(),
    }


def write_lines(path, lines):
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, mtime=0) as gz:
        for line in lines:
            gz.write((json.dumps(line, separators=(",", ":")) + "\n").encode("ascii"))
    with open(path, "wb") as f:
        f.write(buf.getvalue())


def record_episode(path, name, config, seed, heuristic_prob, cap):
    env = make_env(config)
    obs, _ = env.reset(seed=seed)
    prng = np.random.default_rng([seed, 1])
    header = {
        "type": "header",
        "format": "rware-trajectory/1",
        "name": name,
        "versions": versions(),
        "config": config,
        "seed": seed,
        "policy": {
            "kind": "mixed-heuristic-random",
            "heuristic_prob": heuristic_prob,
            "policy_rng": f"numpy.random.default_rng([{seed}, 1])",
            "max_steps_recorded": cap,
        },
        "legend": LEGEND,
        "layout": layout_json(env),
        "obs_dim": len(obs[0]),
        "initial_state": dump_state(env),
        "initial_obs": obs_json(obs),
    }
    lines = [header]
    totals = [0.0] * env.n_agents
    counts = collections.Counter()
    done = False
    t = 0
    while t < cap and not done:
        before = dump_state(env)
        actions = policy_actions(env, prng, heuristic_prob)
        res = do_step(env, actions)
        done = res["done"]
        for i, r in enumerate(res["rewards"]):
            totals[i] += r
        for i, (b, a) in enumerate(zip(before["agents"], res["state_after"]["agents"])):
            req = actions[i][0] if env.msg_bits > 0 else actions[i]
            counts["pickups"] += b["carrying"] is None and a["carrying"] is not None
            counts["drops"] += b["carrying"] is not None and a["carrying"] is None
            counts["blocked"] += req == 1 and res["effective_actions"][i] == 0
        counts["deliveries"] += len(res["deliveries"])
        line = {"type": "step", "t": t, "state_before": before, "actions": actions}
        line.update(res)
        # key order of docs/reference-format.md
        order = ["type", "t", "state_before", "actions", "effective_actions", "rewards", "obs",
                 "done", "truncated", "deliveries", "state_after"]
        lines.append({k: line[k] for k in order})
        t += 1
    lines.append({
        "type": "end",
        "steps": t,
        "done": done,
        "total_rewards": totals,
        "deliveries": counts["deliveries"],
        "pickups": counts["pickups"],
        "drops": counts["drops"],
        "blocked_forwards": counts["blocked"],
    })
    write_lines(path, lines)
    return t, counts


def base_config(cols, height, rows, n, q, *, msg_bits=0, sensor_range=1, reward="INDIVIDUAL",
                max_steps=500, max_inactivity=None, layout=None, **extra):
    c = {
        "msg_bits": msg_bits,
        "sensor_range": sensor_range,
        "max_inactivity_steps": max_inactivity,
        "max_steps": max_steps,
        "reward_type": reward,
        "shelf_columns": cols,
        "column_height": height,
        "shelf_rows": rows,
        "n_agents": n,
        "request_queue_size": q,
    }
    if layout is not None:
        c["layout"] = layout
    c.update(extra)
    return c


CUSTOM_LAYOUT = """
x.x.x.x
x.x.x.x
.......
x.xgx.x
...g...
"""

CUSTOM_LAYOUT_2 = """
xx..xx..xx
xx..xx..xx
..........
g........g
"""

# name, config, seeds, heuristic_prob, cap
EPISODES = [
    ("tiny-1ag", base_config(3, 8, 1, 1, 1), [0, 1], 0.9, 300),
    ("tiny-2ag", base_config(3, 8, 1, 2, 2), [0, 1, 2], 0.85, 300),
    ("tiny-4ag-global", base_config(3, 8, 1, 4, 4, reward="GLOBAL"), [3, 4], 0.8, 250),
    ("tiny-8ag-dense", base_config(3, 8, 1, 8, 8), [5, 6], 0.7, 250),
    ("tiny-3ag-two-stage", base_config(3, 8, 1, 3, 3, reward="TWO_STAGE"), [7, 8], 0.85, 300),
    ("tiny-2ag-msg2-r2", base_config(3, 8, 1, 2, 2, msg_bits=2, sensor_range=2), [9], 0.85, 200),
    ("tiny-2ag-inactivity", base_config(3, 8, 1, 2, 2, max_steps=None, max_inactivity=40), [10, 11], 0.3, 300),
    ("tiny-2ag-maxsteps", base_config(3, 8, 1, 2, 2, max_steps=60), [12], 0.85, 100),
    ("tiny-1ag-hard-empty-queue", base_config(3, 8, 1, 1, 0), [13], 0.9, 80),
    ("small-4ag", base_config(3, 8, 2, 4, 4), [14, 15], 0.85, 250),
    ("small-6ag-easy-r2", base_config(3, 8, 2, 6, 12, sensor_range=2), [16], 0.85, 200),
    ("medium-5ag-two-stage-msg1", base_config(5, 8, 2, 5, 5, msg_bits=1, reward="TWO_STAGE"), [17], 0.85, 200),
    ("medium-3ag-norm", base_config(5, 8, 2, 3, 3, normalised_coordinates=True), [18], 0.85, 150),
    ("custom-3ag", base_config(3, 8, 1, 3, 3, layout=CUSTOM_LAYOUT, max_steps=150), [19, 20], 0.85, 150),
    ("custom2-2ag-global-r2", base_config(3, 8, 1, 2, 2, layout=CUSTOM_LAYOUT_2, reward="GLOBAL",
                                          sensor_range=2, max_steps=120), [21], 0.85, 150),
]


# ----------------------------------------------------------------------------- cases


class _InsertionOrderNodes:
    """Stands in for networkx's show_nodes without the `.nodes` attribute, so
    subgraph views iterate in graph insertion order (the counterfactual)."""

    def __init__(self, nodes):
        self._n = set(nodes)

    def __call__(self, node):
        return node in self._n


def step_with_insertion_order(env, actions):
    orig = nx.filters.show_nodes
    nx.filters.show_nodes = _InsertionOrderNodes
    try:
        env.step(actions)
    finally:
        nx.filters.show_nodes = orig
    return [(a.x, a.y) for a in env.agents]


def case_line(name, notes, config, seed, state, actions, extra=None):
    env = make_env(config)
    env.reset(seed=seed)
    load_state(env, state)
    res = do_step(env, actions)
    line = {"type": "case", "name": name, "notes": notes, "config": config, "seed": seed,
            "state_before": state, "actions": actions}
    line.update(res)
    if extra:
        line.update(extra)
    return line


def state_from(config, seed, agents, queue=None, shelves_override=None):
    """A state of a fresh env with agents placed by hand: (x, y, dir, carrying-from-cell)."""
    env = make_env(config)
    env.reset(seed=seed)
    st = dump_state(env)
    st["agents"] = []
    shelf_at = {tuple(c): i + 1 for i, c in enumerate(st["shelves"])}
    for (x, y, d, carry) in agents:
        a = {"x": x, "y": y, "dir": d, "carrying": None, "has_delivered": False}
        if config["msg_bits"] > 0:
            a["message"] = [0] * config["msg_bits"]
        if carry:
            sid = shelf_at.get((x, y))
            if sid is None:  # bring some free shelf over (off a highway cell we do not use)
                sid = next(i + 1 for i, c in enumerate(st["shelves"])
                           if tuple(c) not in [(b[0], b[1]) for b in agents]
                           and all(s["carrying"] != i + 1 for s in st["agents"]))
                del shelf_at[tuple(st["shelves"][sid - 1])]
                st["shelves"][sid - 1] = [x, y]
                shelf_at[(x, y)] = sid
            a["carrying"] = sid
        st["agents"].append(a)
    if queue is not None:
        st["request_queue"] = queue
    return st


U, D, L, R = 0, 1, 2, 3
F, N, TL, TR, T = 1, 0, 2, 3, 4


def hand_cases():
    cases = []

    def add(name, notes, n, agents, actions, cols=3, rows=1, q=None, reward="INDIVIDUAL", queue=None, **kw):
        cfg = base_config(cols, 8, rows, n, q if q is not None else n, reward=reward, **kw)
        st = state_from(cfg, 0, agents, queue=queue)
        cases.append(case_line(name, notes, cfg, 0, st, actions))

    add("two_contest_one_cell", "two agents, one empty cell: insertion order decides", 2,
        [(3, 0, R, False), (5, 0, L, False)], [F, F])
    add("longest_queue_wins", "a queue of two beats a single agent", 3,
        [(2, 0, R, False), (4, 0, L, False), (5, 0, L, False)], [F, F, F])
    add("swap_freezes_queue", "a 2-cycle freezes the pair and the agent behind", 3,
        [(3, 0, R, False), (4, 0, L, False), (5, 0, L, False)], [F, F, F])
    add("rotation_of_four", "four agents rotate round a 2x2 block, a fifth queues into it", 5,
        [(3, 0, R, False), (4, 0, D, False), (4, 1, L, False), (3, 1, U, False), (2, 0, R, False)],
        [F, F, F, F, F])
    add("wall_bump_blocks_queue", "FORWARD into the wall stays FORWARD and blocks the queue", 2,
        [(0, 0, U, False), (0, 1, U, False)], [F, F])
    add("loaded_blocked_by_standing_shelf", "a loaded agent cannot enter a shelf cell", 1,
        [(0, 1, R, True)], [F])
    add("loaded_blocked_even_if_unloaded_leaves", "the unloaded agent under the shelf drives off; the loaded one is still cancelled", 2,
        [(0, 1, R, True), (1, 1, R, False)], [F, F])
    add("loaded_follows_carrier", "a loaded agent may follow a carrier that leaves", 2,
        [(3, 2, L, True), (2, 2, U, True)], [F, F])
    add("unloaded_under_shelves", "unloaded agents pass under shelves", 1, [(1, 1, D, False)], [F])
    add("pickup_and_turns", "pickup under a shelf, turns both ways", 3,
        [(1, 1, U, False), (3, 3, U, False), (6, 6, L, False)], [T, TL, TR])
    add("drop_on_highway_refused", "a loaded agent cannot drop in an aisle", 1, [(3, 3, U, True)], [T])
    # deliveries
    cfg = base_config(3, 8, 1, 2, 2)
    st = state_from(cfg, 0, [(4, 9, D, True), (8, 8, U, False)])
    st["request_queue"] = [st["agents"][0]["carrying"], 5]
    cases.append(case_line("delivery_on_arrival", "stepping onto a goal delivers without TOGGLE", cfg, 0, st, [F, N]))
    for reward in ["GLOBAL", "TWO_STAGE"]:
        cfg = base_config(3, 8, 1, 2, 2, reward=reward)
        st = state_from(cfg, 0, [(4, 9, D, True), (5, 9, D, True)])
        st["request_queue"] = [st["agents"][1]["carrying"], st["agents"][0]["carrying"]]
        cases.append(case_line(f"double_delivery_{reward.lower()}", "both goals deliver in one step", cfg, 0, st, [F, F]))
    cfg = base_config(3, 8, 1, 2, 2, reward="TWO_STAGE")
    st = state_from(cfg, 0, [(1, 2, U, True), (8, 8, U, False)])
    st["agents"][0]["has_delivered"] = True
    cases.append(case_line("two_stage_second_half", "a drop after a delivery pays the second 0.5", cfg, 0, st, [T, N]))
    # a redraw that requests the shelf already standing on goal 2 pays out twice
    cfg = base_config(3, 8, 1, 2, 1)
    for seed in range(200):
        st = state_from(cfg, 0, [(4, 9, D, True), (5, 10, D, True)])
        st["request_queue"] = [st["agents"][0]["carrying"]]
        st["rng"] = rng_state(np.random.default_rng(seed))
        # check for a double payout
        env2 = make_env(cfg)
        env2.reset(seed=0)
        load_state(env2, st)
        res = do_step(env2, [F, N])
        if len(res["deliveries"]) == 2:
            cases.append(case_line("redraw_pays_other_goal", "the redraw requests the shelf on goal 2, which delivers in the same step",
                                   cfg, 0, st, [F, N]))
            break
    return cases


def random_cases(count, seed):
    rnd = random.Random(seed)
    out = []
    presets = [(3, 1), (3, 2), (5, 2)]
    k = 0
    while len(out) < count:
        cols, rows = rnd.choice(presets)
        h, w = (8 + 1) * rows + 2, 3 * cols + 1
        n = rnd.randint(2, 19)
        q = rnd.randint(1, 6)
        cfg = base_config(cols, 8, rows, n, q, msg_bits=rnd.choice([0, 0, 1]),
                          sensor_range=rnd.choice([1, 1, 2]),
                          reward=rnd.choice(["GLOBAL", "INDIVIDUAL", "TWO_STAGE"]))
        # agents packed into a random window so that they collide
        wx, wy = rnd.randint(0, w - 4), rnd.randint(0, h - 4)
        ww, wh = rnd.randint(3, min(7, w - wx)), rnd.randint(3, min(7, h - wy))
        cells = [(x, y) for x in range(wx, wx + ww) for y in range(wy, wy + wh)]
        if len(cells) < n:
            n = len(cells)
            cfg["n_agents"] = n
        picks = rnd.sample(cells, n)
        agents = [(x, y, rnd.randrange(4), rnd.random() < 0.3) for x, y in picks]
        try:
            st = state_from(cfg, k, agents)
        except StopIteration:
            continue
        env = make_env(cfg)
        env.reset(seed=k)
        shelves_n = len(env.shelfs)
        st["request_queue"] = rnd.sample(range(1, shelves_n + 1), q)
        actions = []
        for _ in range(n):
            a = F if rnd.random() < 0.75 else rnd.randrange(5)
            actions.append([a] + [rnd.randrange(2) for _ in range(cfg["msg_bits"])] if cfg["msg_bits"] else a)
        # outcome with the real networkx vs with plain insertion order
        e1 = make_env(cfg); e1.reset(seed=k); load_state(e1, st)
        e1.step(actions)
        real = [(a.x, a.y) for a in e1.agents]
        e2 = make_env(cfg); e2.reset(seed=k); load_state(e2, st)
        counter = step_with_insertion_order(e2, actions)
        tie = has_equal_depth_tie(cfg, st, actions)
        if real != counter:
            notes = "tie broken by CPython set order; insertion order would differ"
        elif tie == "set":
            notes = "tie broken by CPython set order; insertion order gives the same"
        elif tie == "insertion":
            notes = "tie broken by graph insertion order"
        else:
            notes = "no tie between equally deep queues"
        line = case_line(f"random_{len(out):03d}", notes, cfg, k, st, actions,
                         extra={"set_order_decides": real != counter})
        out.append(line)
        k += 1
    return out


def has_equal_depth_tie(cfg, st, actions):
    """'set', 'insertion' or None: whether some train had two equally deep contenders."""
    env = make_env(cfg); env.reset(seed=0); load_state(env, st)
    for agent, action in zip(env.agents, actions):
        agent.req_action = Action(action[0] if cfg["msg_bits"] else action)
    G = nx.DiGraph()
    for agent in env.agents:
        start = agent.x, agent.y
        target = agent.req_location(env.grid_size)
        if (agent.carrying_shelf and start != target and env.grid[1, target[1], target[0]]
                and not (env.grid[0, target[1], target[0]]
                         and env.agents[env.grid[0, target[1], target[0]] - 1].carrying_shelf)):
            G.add_edge(start, start)
        else:
            G.add_edge(start, target)
    kind = None
    for c in nx.weakly_connected_components(G):
        comp = G.subgraph(c)
        try:
            nx.find_cycle(comp)
            continue
        except nx.NetworkXNoCycle:
            pass
        depth = {}
        for v in nx.topological_sort(comp):
            depth[v] = max((depth[u] + 1 for u in comp.pred[v]), default=0)
        sink = max(depth, key=depth.get)
        cur = sink
        while comp.pred[cur]:
            best = max(depth[u] for u in comp.pred[cur])
            tied = [u for u in comp.pred[cur] if depth[u] == best]
            if len(tied) > 1:
                kind = "set" if 2 * len(c) < len(G) else (kind or "insertion")
            cur = tied[0]
    return kind


# ----------------------------------------------------------------------------- other observation types


def obs_variant_json(o):
    """DICT / IMAGE / IMAGE_DICT observations as plain JSON."""
    if isinstance(o, dict) and "sensors" in o:
        me = o["self"]
        return {
            "self": {
                "location": [int(v) for v in me["location"]],
                "carrying_shelf": int(me["carrying_shelf"][0]),
                "direction": int(me["direction"]),
                "on_highway": int(me["on_highway"][0]),
            },
            "sensors": [{
                "has_agent": int(c["has_agent"][0]),
                "direction": int(c["direction"]),
                "local_message": None if c["local_message"] is None else [int(b) for b in c["local_message"]],
                "has_shelf": int(c["has_shelf"][0]),
                "shelf_requested": int(c["shelf_requested"][0]),
            } for c in o["sensors"]],
        }
    if isinstance(o, dict):
        return {"image": [num(v) for v in np.asarray(o["image"]).reshape(-1)],
                "features": [num(v) for v in o["features"]]}
    return {"image": [num(v) for v in np.asarray(o).reshape(-1)]}


def record_obs_variants(path):
    """States after random play with the package's DICT, IMAGE and IMAGE_DICT observations."""
    from rware.warehouse import ObservationType
    variants = [
        ("DICT", base_config(3, 8, 1, 3, 3, msg_bits=1), {}),
        ("DICT", base_config(3, 8, 2, 4, 4, sensor_range=2, normalised_coordinates=True), {}),
        ("IMAGE", base_config(3, 8, 2, 4, 4, sensor_range=2), {}),
        ("IMAGE", base_config(3, 8, 1, 5, 3), {"image_observation_directional": False}),
        ("IMAGE_DICT", base_config(5, 8, 2, 6, 6, sensor_range=3), {}),
    ]
    lines = []
    for k, (kind, cfg, extra) in enumerate(variants):
        cfg = dict(cfg, observation_type=kind, **extra)
        kw = dict(cfg, reward_type=RewardType[cfg["reward_type"]], observation_type=ObservationType[kind])
        env = Warehouse(**kw)
        rng = np.random.default_rng(k)
        obs, _ = env.reset(seed=k)
        for t in range(40):
            if t % 4 == 0:
                lines.append({"type": "obs_variant", "config": cfg, "state": dump_state(env),
                              "obs": [obs_variant_json(o) for o in obs]})
            acts = [int(a) for a in rng.integers(5, size=env.n_agents)]
            if env.msg_bits:
                acts = [[a] + [int(b) for b in rng.integers(2, size=env.msg_bits)] for a in acts]
            obs, *_ = env.step(acts)
    write_lines(path, lines)


# ----------------------------------------------------------------------------- CPython sets


def record_pysets(path, count, seed):
    rnd = random.Random(seed)
    lines = []
    for _ in range(count):
        n = rnd.randint(1, 70)
        span = rnd.choice([5, 12, 30, 200])
        pool = [(x, y) for x in range(span) for y in range(span)]
        keys = rnd.sample(pool, min(n, len(pool)))
        s1 = set()
        for key in keys:
            s1.add(key)
        s2 = set(iter(s1))
        lines.append({"type": "pyset", "inserted": [list(k) for k in keys],
                      "order": [list(k) for k in s1], "reinserted_order": [list(k) for k in s2]})
    write_lines(path, lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="directory for the trajectory and case files")
    ap.add_argument("--cases", type=int, default=300, help="random dense one-step cases (default 300)")
    ap.add_argument("--fuzz", type=int, default=0, help="instead: N random-config episodes")
    ap.add_argument("--fuzz-seed", type=int, default=0)
    ap.add_argument("--pysets", help="write CPython set iteration orders to this file and exit")
    ap.add_argument("--obs-variants", help="write DICT/IMAGE/IMAGE_DICT observations to this file and exit")
    args = ap.parse_args()
    if args.pysets:
        record_pysets(args.pysets, 400, 7)
        return
    if args.obs_variants:
        record_obs_variants(args.obs_variants)
        return
    if not args.out:
        ap.error("--out is required")
    os.makedirs(args.out, exist_ok=True)
    if args.fuzz:
        rnd = random.Random(args.fuzz_seed)
        total = 0
        for i in range(args.fuzz):
            cols, rows = rnd.choice([(1, 2), (3, 1), (3, 2), (5, 1), (5, 2), (3, 3)])
            height = rnd.randint(2, 8)
            n = rnd.randint(1, 10)
            S = 2 * height * cols * rows - 2 * height
            if S < 2:
                continue
            q = rnd.randint(0, min(8, S - 1))
            cfg = base_config(cols, height, rows, n, q, msg_bits=rnd.choice([0, 0, 1, 2]),
                              sensor_range=rnd.randint(1, 3),
                              reward=rnd.choice(["GLOBAL", "INDIVIDUAL", "TWO_STAGE"]),
                              max_steps=rnd.choice([None, 50, 200]),
                              max_inactivity=rnd.choice([None, None, 30]),
                              normalised_coordinates=rnd.random() < 0.2)
            (h, w) = ((height + 1) * rows + 2, 3 * cols + 1)
            if n > h * w:
                continue
            seed = rnd.randrange(2**63)
            steps, _ = record_episode(os.path.join(args.out, f"fuzz_{i:04d}.jsonl.gz"), f"fuzz-{i}", cfg, seed,
                                      rnd.choice([0.3, 0.7, 0.9]), 200)
            total += steps
        print(f"recorded {args.fuzz} fuzz episodes, {total} steps")
        return
    total = collections.Counter()
    for name, cfg, seeds, prob, cap in EPISODES:
        for seed in seeds:
            steps, counts = record_episode(os.path.join(args.out, f"{name}_s{seed}.jsonl.gz"), name, cfg, seed, prob, cap)
            total["files"] += 1
            total["steps"] += steps
            total.update(counts)
            print(f"{name} seed {seed}: {steps} steps, {counts['deliveries']} deliveries, "
                  f"{counts['pickups']} pickups, {counts['blocked']} blocked", file=sys.stderr)
    hand = hand_cases()
    write_lines(os.path.join(args.out, "cases_hand.jsonl.gz"), hand)
    rnd_cases = random_cases(args.cases, 2026)
    write_lines(os.path.join(args.out, "cases_random.jsonl.gz"), rnd_cases)
    decides = sum(1 for c in rnd_cases if c["set_order_decides"])
    print(f"{total['files']} trajectories, {total['steps']} steps, {total['deliveries']} deliveries; "
          f"{len(hand)} hand cases; {len(rnd_cases)} random cases, set order decides in {decides}")


if __name__ == "__main__":
    main()
