"""Latency of a policy call in process and through the websocket server on localhost, for the two inputs the
paper uses: Bridge (one 224 x 224 camera + its anchor: 2 images, chunk 5, 1 action run) and xLerobot (three
cameras at 252 x 308 + one anchor view: 4 images, 12-d chunk 50, 5 actions run; Paper §IV-B reports about
300 ms per inference on an RTX 4090).

    python benchmarks/serving_latency.py --configs bridge,xlerobot --out serving_latency.json
    python benchmarks/serving_latency.py --tiny --calls 3          # CPU smoke test of the same code path

Rows per input: in-process `Policy.act` (one robot), the round trip of one client through the server, and 8
clients at once (each robot's round trip, and how many rows the server's forward passes held). Frames are sent
at the cameras' sizes (Bridge 256 x 256 as stored, xLerobot 640 x 480), so the server's resize is timed too.
Weights are random (`timing_params`): the cost does not depend on their values. Compilation is excluded (the
server compiles batch sizes 1 and 8 before the clients connect; a batch of 2-7 is padded to 8). The persistent
compilation cache (`--cache-dir`) lets a second run skip the compiles.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import threading
import time

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from anchorvla_jax.arguments import ArgumentParser  # noqa: E402
from anchorvla_jax.inference.checkpoints import random_bundle  # noqa: E402
from anchorvla_jax.inference.policy import Policy, PolicyOptions  # noqa: E402
from anchorvla_jax.serving.client import PolicyClient  # noqa: E402
from anchorvla_jax.serving.server import PolicyServer  # noqa: E402
from anchorvla_jax.training import config as config_lib  # noqa: E402

INPUTS = {
    # name: (config file, camera frame (height, width), actions run per call)
    "bridge": ("configs/bridge_anchor4d.py", (256, 256), 1),
    "xlerobot": ("configs/xlerobot_anchor4d.py", (480, 640), 5),
}


def build_policy(name: str, tiny: bool) -> Policy:
    path, _, execute_steps = INPUTS[name]
    c = config_lib.from_file(ROOT / path)
    if tiny:
        config_lib.use_tiny_sizes(c.model)
        if c.model.image_width:  # keep the recipe's non-square images, at CPU size
            c.model.image_width = 84
        c.model.prompt_length = 192
    return Policy(random_bundle(c, seed=0), PolicyOptions(execute_steps=execute_steps))


def observation(policy: Policy, frame_shape, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 256, (*frame_shape, 3), dtype=np.uint8) for c in policy.cameras},
            "state": rng.normal(0, 0.1, policy.state_dim).astype(np.float32)}


def summary_ms(seconds: list[float]) -> dict:
    ms = sorted(1000 * s for s in seconds)
    return {"calls": len(ms), "median_ms": statistics.median(ms), "mean_ms": statistics.fmean(ms),
            "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))], "min_ms": ms[0]}


def time_in_process(policy: Policy, frame_shape, calls: int) -> dict:
    policy.reset("pick up the cup", seed=0)
    policy.act(observation(policy, frame_shape, 0))  # the episode's first call also fills the anchor caches
    times = []
    for i in range(calls):
        obs = observation(policy, frame_shape, i + 1)
        start = time.perf_counter()
        policy.act(obs)  # returns numpy arrays: the device work is included
        times.append(time.perf_counter() - start)
    return summary_ms(times)


def time_clients(server: PolicyServer, policy: Policy, frame_shape, clients: int, calls: int) -> dict:
    uri = f"ws://127.0.0.1:{server.port}"
    connections = [PolicyClient(uri) for _ in range(clients)]
    frames = [observation(policy, frame_shape, 100 + k) for k in range(clients)]
    times: list[list[float]] = [[] for _ in range(clients)]
    spans: list[tuple[float, float]] = []
    server_ms: list[float] = []
    first_timed_pass: list[int] = []
    start_together = threading.Barrier(clients, action=lambda: first_timed_pass.append(len(server.batch_sizes)))

    def robot(k: int):
        client = connections[k]
        client.reset(f"task of robot {k}", seed=k)
        client.act(frames[k])  # the anchor call
        start_together.wait()
        begin = time.perf_counter()
        for _ in range(calls):
            start = time.perf_counter()
            out = client.act(frames[k])
            times[k].append(time.perf_counter() - start)
            server_ms.append(out["timing"]["infer_ms"])
        spans.append((begin, time.perf_counter()))

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for c in connections:
        c.close()
    sizes = server.batch_sizes[first_timed_pass[0]:]
    out = summary_ms([t for per_robot in times for t in per_robot])
    out.update({"clients": clients, "server_forward_median_ms": statistics.median(server_ms),
                "rows_per_forward_pass": statistics.fmean(sizes),
                "calls_per_s": clients * calls / (max(e for _, e in spans) - min(b for b, _ in spans))})
    return out


def main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="bridge,xlerobot", help="comma-separated: bridge, xlerobot")
    parser.add_argument("--calls", type=int, default=30, help="timed calls per row (per client)")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--tiny", action="store_true", help="tiny model sizes, to smoke-test on a CPU")
    parser.add_argument("--cache-dir", default=str(ROOT / ".jax_cache"), help="persistent compilation cache")
    parser.add_argument("--out", default=None, help="JSON of every row")
    args = parser.parse_args(argv)
    jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    results = {"device": str(jax.devices()[0].device_kind), "tiny": args.tiny, "rows": []}
    for name in [n for n in args.configs.split(",") if n]:
        _, frame_shape, _ = INPUTS[name]
        policy = build_policy(name, args.tiny)
        m = policy.metadata()
        images = len(m["cameras"]) + len(m["anchor_cameras"])
        print(f"{name}: {images} images of {m['image_size']['height']}x{m['image_size']['width']} per call, chunk "
              f"{m['action_horizon']} x {m['action_dim']}, {m['execute_steps']} run", flush=True)
        # A batch waits (at most 50 ms) only for robots that have not sent yet, so lock-step robots share a pass
        # and a lone robot is served at once.
        server = PolicyServer(policy, "127.0.0.1", 0, max_batch=args.clients, batch_window_s=0.05,
                              buckets=(1, args.clients))
        t0 = time.perf_counter()
        compile_s = server.warm_up()
        server.start_in_thread()
        rows = {
            "in_process_act": time_in_process(policy, frame_shape, args.calls),
            "server_1_client": time_clients(server, policy, frame_shape, 1, args.calls),
            f"server_{args.clients}_clients": time_clients(server, policy, frame_shape, args.clients, args.calls),
        }
        server.stop()
        for row, values in rows.items():
            results["rows"].append({"input": name, "row": row, "images": images, "frame": list(frame_shape),
                                    "compile_s": compile_s, **values})
            extra = ""
            if "clients" in values:
                extra = (f", server forward {values['server_forward_median_ms']:.1f} ms, "
                         f"{values['rows_per_forward_pass']:.1f} rows/pass, {values['calls_per_s']:.1f} calls/s")
            print(f"  {row:>18}: median {values['median_ms']:.1f} ms, p90 {values['p90_ms']:.1f} ms{extra}", flush=True)
        print(f"  (compile + warm-up {compile_s:.1f} s, total {time.perf_counter() - t0:.1f} s)", flush=True)
        del policy, server
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(results, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
