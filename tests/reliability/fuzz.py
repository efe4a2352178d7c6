"""Fuzz a real kf-serve with mutated act requests; every message must get exactly one coded reply (a script).

    python -m tests.reliability.fuzz [--n 100000] [--ckpt checkpoints/dexart-bucket-small] [--senders 8] [--out results/reliability/fuzz.json]

Starts kf-serve on a free 127.0.0.1 port and sends ``--n`` messages from ``--senders`` threads, each
with its own Zenoh session, through tests/reliability/wire_client.py (written from docs/protocol.md; it imports
nothing of this package). Each message is a valid act request for the served policy, mutated:

- byte level: bits flipped, truncated, a span deleted, duplicated or overwritten, bytes inserted or
  appended, or random bytes of any length;
- structure level: header and request fields dropped or replaced by values of any type (huge and
  negative integers, NaN, long strings, bins, nested maps and lists, arrays of any dtype and shape),
  obs keys dropped, added or renamed, arrays of the wrong shape, dtype or rank, NaN / inf / 1e30 in
  them, ext types with forged headers.

Counted: replies per code (ok and each error code), timeouts (Zenoh's own 'Timeout' reply or no
reply) of messages the server should answer, messages over twice ``max_message_bytes`` that Zenoh
dropped unanswered by design (``dropped_by_zenoh``), replies that are not one decodable protocol message, and whether the server is still alive
and answers a valid request at the end. The server's RSS is read from /proc after a warm-up and at the
end. Writes ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np

from koopmanflow.procs import stop  # noqa: E402
from koopmanflow.protocol.transport import free_port  # noqa: E402
from tests.reliability.wire_client import DTYPES, EXT_NDARRAY, WireClient, pack, unpack  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CODES = {"bad_request", "bad_shape", "non_finite", "too_large", "version", "overloaded", "internal",
         "non_finite_output"}


# ---------------------------------------------------------------- mutations
def random_value(rng: np.random.Generator, depth: int = 0):
    """A value of any msgpack-able type, numpy arrays included."""
    k = int(rng.integers(0, 14 if depth < 2 else 10))
    if k == 0:
        return None
    if k == 1:
        return bool(rng.integers(2))
    if k == 2:
        return int(rng.choice([0, 1, -1, 2**31, -2**31, 2**63 - 1, -2**63, 2**64 - 1, int(rng.integers(-1e9, 1e9))]))
    if k == 3:
        return float(rng.choice([0.0, -0.0, 1.5, np.nan, np.inf, -np.inf, 1e308, -1e-308]))
    if k == 4:
        return "x" * int(rng.choice([0, 1, 128, 129, 10_000]))
    if k == 5:
        return bytes(rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8))
    if k in (6, 7, 8, 9):
        return random_array(rng)
    if k in (10, 11):
        return [random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))]
    if k == 12:
        return {str(random_value(rng, 2)): random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))}
    return msgpack.ExtType(int(rng.choice([EXT_NDARRAY, 2, 7, -1])), bytes(rng.integers(0, 256, int(rng.integers(0, 40)),
                                                                                         dtype=np.uint8)))


def random_array(rng: np.random.Generator, shape=None, dtype=None) -> np.ndarray:
    dt = np.dtype(dtype or DTYPES[int(rng.integers(len(DTYPES)))])
    if shape is None:
        ndim = int(rng.choice([0, 1, 2, 3, 8, 9]))
        shape = tuple(int(rng.choice([0, 1, 2, 3, 5])) for _ in range(ndim))
    a = rng.standard_normal(shape if shape else ()).astype(dt) if dt.kind in "fiu" else rng.integers(0, 2, shape).astype(dt)
    return np.asarray(a)


def forged_ext(rng: np.random.Generator) -> msgpack.ExtType:
    """An ndarray ext whose header lies: unknown dtype code, too many dims, shape and data disagree."""
    code, ndim = int(rng.integers(0, 20)), int(rng.integers(0, 12))
    shape = rng.integers(0, 2**32, ndim, dtype=np.uint64) if rng.random() < 0.3 else rng.integers(0, 6, ndim)
    head = bytes([code, ndim]) + b"".join(int(d).to_bytes(4, "little") for d in shape)
    body = bytes(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8))
    return msgpack.ExtType(EXT_NDARRAY, (head + body)[: int(rng.integers(0, len(head + body) + 1))])


def mutate_obs(rng: np.random.Generator, obs: dict) -> dict:
    obs = dict(obs)
    key = list(obs)[int(rng.integers(len(obs)))]
    k = int(rng.integers(0, 9))
    if not isinstance(obs[key], np.ndarray) and k in (3, 4, 5, 8):
        k = 2  # an earlier mutation replaced the array: replace it again
    if k == 0:
        del obs[key]
    elif k == 1:
        obs["extra_" + str(int(rng.integers(100)))] = random_array(rng)
    elif k == 2:
        obs[key] = random_array(rng)  # any shape, any dtype
    elif k == 3:
        obs[key] = obs[key].astype(DTYPES[int(rng.integers(len(DTYPES)))])
    elif k == 4:
        a = obs[key].copy()
        a.flat[int(rng.integers(a.size))] = rng.choice([np.nan, np.inf, -np.inf])
        obs[key] = a
    elif k == 5:
        obs[key] = obs[key] * float(rng.choice([1e9, 1e30, -1e30]))
    elif k == 6:
        obs[key] = forged_ext(rng)
    elif k == 7:
        obs[key] = random_value(rng)
    else:
        obs[key] = obs[key][..., : max(0, obs[key].shape[-1] - 1)]
    return obs


def mutate_structure(rng: np.random.Generator, msg: dict):
    msg = dict(msg)
    for _ in range(int(rng.integers(1, 4))):
        k = int(rng.integers(0, 7))
        field = str(rng.choice(["v", "type", "id", "obs", "step", "episode", "nfe", "seed", "recording", "rec_step"]))
        if k == 0:
            msg.pop(field, None)
        elif k in (1, 2):
            msg[field] = random_value(rng)
        elif k == 3 and isinstance(msg.get("obs"), dict) and msg["obs"]:
            msg["obs"] = mutate_obs(rng, msg["obs"])
        elif k == 4:
            msg[str(random_value(rng, 2))] = random_value(rng)
        elif k == 5:
            return random_value(rng)  # not a map at all
        else:
            msg[field] = forged_ext(rng)
    return msg


def mutate_bytes(rng: np.random.Generator, buf: bytes) -> bytes:
    b = bytearray(buf)
    k = int(rng.integers(0, 8))
    n = len(b)
    if k == 0:
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(n))
            b[i] ^= 1 << int(rng.integers(8))
    elif k == 1:
        b = b[: int(rng.integers(0, n))]
    elif k == 2:
        i = int(rng.integers(n))
        del b[i: i + int(rng.integers(1, 64))]
    elif k == 3:
        i, j = sorted(int(x) for x in rng.integers(0, n, 2))
        b[i:i] = b[i:j]
    elif k == 4:
        i = int(rng.integers(n))
        m = int(rng.integers(1, 32))
        b[i: i + m] = bytes(rng.integers(0, 256, m, dtype=np.uint8))
    elif k == 5:
        i = int(rng.integers(n))
        b[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 32)), dtype=np.uint8))
    elif k == 6:
        b += bytes(rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8))
    else:
        b = bytearray(rng.integers(0, 256, int(rng.choice([0, 1, 7, 100, 5000])), dtype=np.uint8))
    return bytes(b)


def valid_request(rng: np.random.Generator, meta: dict, rid: int) -> dict:
    p = meta["policy"]
    obs = {k: (rng.standard_normal((p["n_obs_steps"], *s["shape"])) * 0.1).astype(s["dtype"])
           for k, s in p["obs_spec"].items()}
    return {"v": 1, "type": "act", "id": rid, "obs": obs, "step": int(rng.integers(0, 100)),
            "nfe": int(rng.choice([1, 2])), "seed": int(rng.integers(0, 1000))}


def fuzzed(rng: np.random.Generator, meta: dict, rid: int) -> bytes:
    """One message: 10% valid, 45% structure-mutated, 45% byte-mutated."""
    msg = valid_request(rng, meta, rid)
    u = rng.random()
    if u < 0.1:
        return pack(msg)
    if u < 0.55:
        try:
            return pack(mutate_structure(rng, msg))
        except (TypeError, ValueError, OverflowError):  # e.g. an int beyond 64 bits: send it as bytes then
            return mutate_bytes(rng, pack(msg))
    return mutate_bytes(rng, pack(msg))


def classify(replies: list) -> str:
    """'ok', an error code, 'timeout', or 'bad:<why>' for anything that is not exactly one coded reply."""
    if not replies:
        return "timeout"  # the query ended without a reply
    if len(replies) != 1:
        return f"bad:{len(replies)} replies"
    kind, body = replies[0]
    if kind == "zenoh":
        return "timeout" if body == "Timeout" else f"bad:zenoh {body[:40]}"
    if kind == "ok":
        return "ok" if isinstance(body, dict) and body.get("type") == "act_reply" else "bad:ok not act_reply"
    if kind == "error" and isinstance(body, dict) and body.get("type") == "error" and body.get("code") in CODES:
        return body["code"]
    return f"bad:{kind}"


# ---------------------------------------------------------------- the run
def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_server(ckpt: str, ep: str, threads: int) -> subprocess.Popen:
    env = dict(os.environ, RERUN_ANALYTICS="false")
    proc = subprocess.Popen([sys.executable, "-m", "koopmanflow.server.serve", "--ckpt", ckpt, "--listen", ep,
                             "--threads", str(threads)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=ROOT)
    for line in proc.stdout:
        if "serving" in line:
            return proc
    raise RuntimeError(f"kf-serve did not start (exit {proc.wait()})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "dexart-bucket-small"))
    ap.add_argument("--senders", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="kf-serve's torch threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=10.0)
    ap.add_argument("--out", default=str(ROOT / "results" / "reliability" / "fuzz.json"))
    a = ap.parse_args()
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_server(a.ckpt, ep, a.threads)
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # drain its output
    t0 = time.time()
    try:
        with WireClient(ep) as probe:
            meta = probe.meta("kf/*")[0]
        base = f"kf/{meta['policy']['name']}"
        key = f"{base}/act/{meta['replica']}"
        counts: Counter = Counter()
        bad_examples: list = []
        lock = threading.Lock()
        done = [0]
        rss = {"start": rss_mb(proc.pid)}
        warm = min(5000, a.n // 10)

        def sender(i: int) -> None:
            rng = np.random.default_rng([a.seed, i])
            with WireClient(ep) as c:
                for j in range(i, a.n, a.senders):
                    msg = fuzzed(rng, meta, j)
                    verdict = classify(c.query(key, msg, a.timeout))
                    if verdict == "timeout" and len(msg) > 2 * meta["max_message_bytes"]:
                        verdict = "dropped_by_zenoh"  # over kf-serve's Zenoh limit: dropped unanswered, by design
                    with lock:
                        counts[verdict] += 1
                        done[0] += 1
                        if (verdict.startswith("bad:") or verdict == "timeout") and len(bad_examples) < 20:
                            bad_examples.append({"verdict": verdict, "bytes": len(msg), "message_hex": msg[:200].hex()})
                        if done[0] == warm:
                            rss["after_warmup"] = rss_mb(proc.pid)
                        if done[0] % 10_000 == 0:
                            print(f"fuzz: {done[0]}/{a.n} in {time.time() - t0:.0f} s {dict(counts)}", flush=True)

        ts = [threading.Thread(target=sender, args=(i,)) for i in range(a.senders)]
        [t.start() for t in ts]
        [t.join() for t in ts]
        rss["end"] = rss_mb(proc.pid)
        alive = proc.poll() is None
        with WireClient(ep) as c:  # still serving?
            rng = np.random.default_rng(1)
            final = c.act(meta["replica"], base, valid_request(rng, meta, 1)["obs"], step=0) if alive else None
        wall = time.time() - t0
    finally:
        stop(proc)
    crashes = 0 if alive else 1
    timeouts = counts.get("timeout", 0)
    not_coded = sum(v for k, v in counts.items() if k.startswith("bad:"))
    res = {"what": __doc__.split("\n")[0], "command": " ".join(sys.argv), "messages": a.n, "senders": a.senders,
           "wall_s": round(wall, 1), "messages_per_s": round(a.n / wall, 1),
           "replies": dict(sorted(counts.items())), "crashes": crashes, "timeouts": timeouts,
           "not_one_coded_reply": not_coded, "bad_examples": bad_examples,
           "dropped_by_zenoh": counts.get("dropped_by_zenoh", 0),
           "dropped_by_zenoh_means": "messages over twice max_message_bytes: kf-serve's Zenoh drops them before "
                                     "holding them, so they get no reply (docs/protocol.md, Limits); not a timeout "
                                     "of a message the server should have answered",
           "server_alive_at_end": alive, "valid_request_after": None if final is None else final.get("type"),
           "server_rss_mb": {k: round(v, 1) for k, v in rss.items()},
           "rss_growth_after_warmup_mb": round(rss["end"] - rss.get("after_warmup", rss["start"]), 1),
           "server": {"ckpt": os.path.relpath(a.ckpt, ROOT), "policy": meta["policy"]["name"],
                      "max_message_bytes": meta["max_message_bytes"]},
           "ok": bool(alive and timeouts == 0 and not_coded == 0 and final and final.get("type") == "act_reply")}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k != "bad_examples"}, indent=1))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
