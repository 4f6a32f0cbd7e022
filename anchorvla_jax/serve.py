"""Serve a policy to robots over a websocket (protocol: anchorvla_jax/serving/client.py).

    python -m anchorvla_jax.serve --checkpoint runs/bridge_anchor4d [--port 8000] [--execute-steps 1]
    python -m anchorvla_jax.serve --pretrained exported_policy/ --execute-steps 5      # a Policy.export directory

Several robots may connect at once; their requests are batched into one forward pass when they arrive
together. GET http://host:port/healthz answers 200 while it serves. The console shows the project's messages;
library INFO lines go to --log-file.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from typing import Sequence

from anchorvla_jax.arguments import ArgumentParser

log = logging.getLogger("anchorvla_jax.serve")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a training workdir, its checkpoints/ dir or a checkpoints/<step>/ dir")
    source.add_argument("--pretrained", help="a policy directory written by Policy.export")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--dataset-name", default=None, help="whose normalisation statistics un-normalise the actions")
    p.add_argument("--host", default="0.0.0.0")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--max-batch", type=int, default=8, help="most robots served by one forward pass")
    p.add_argument("--batch-window-ms", type=float, default=2.0,
                   help="how long the first request of a batch waits for others")
    p.add_argument("--execute-steps", type=int, default=1, help="actions returned per call (k; xLerobot: 5)")
    p.add_argument("--temporal-ensemble", action="store_true", help="ACT-style temporal ensembling (k = 1)")
    p.add_argument("--num-inference-steps", type=int, default=0, help="DDIM steps (0: the config's)")
    p.add_argument("--anchor-refresh-threshold", type=float, default=None,
                   help="replace the anchor when the mean |pixel difference| (0..255) to it exceeds this")
    p.add_argument("--no-warmup", action="store_true", help="compile on the first requests instead of at start")
    p.add_argument("--log-file", default="serve.log", help="where library INFO lines go")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    # deferred (here and below): the arguments are checked and `--help` answers before jax loads
    from anchorvla_jax.compile_cache import enable_compile_cache
    from anchorvla_jax.logs import quiet_library_logs

    quiet_library_logs(args.log_file)
    enable_compile_cache()
    # deferred: after the compile cache is set, before anything compiles
    from anchorvla_jax.inference.policy import Policy, PolicyOptions
    from anchorvla_jax.serving.server import PolicyServer

    options = PolicyOptions(execute_steps=args.execute_steps, temporal_ensemble=args.temporal_ensemble,
                            num_inference_steps=args.num_inference_steps or None, dataset_name=args.dataset_name,
                            anchor_refresh_threshold=args.anchor_refresh_threshold)
    if args.checkpoint:
        policy = Policy.from_checkpoint(args.checkpoint, options, step=args.step)
    else:
        policy = Policy.from_pretrained(args.pretrained, options)
    server = PolicyServer(policy, args.host, args.port, args.max_batch, args.batch_window_ms / 1000)
    if not args.no_warmup:
        log.info("compiling batch sizes %s ...", server.buckets)
        log.info("compiled in %.1f s", server.warm_up())
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        log.info("stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
