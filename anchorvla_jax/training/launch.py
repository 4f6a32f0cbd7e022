"""Starts a command as N JAX processes on this machine, the way a cluster starts one per host:

    python -m anchorvla_jax.training.launch --processes 2 --cpu-devices 4 -- \\
        python train.py --config configs/sim_tiny.py --config.mesh.data=2 --config.mesh.fsdp=4

Each process gets JAX_COORDINATOR_ADDRESS (a free local port), JAX_NUM_PROCESSES and JAX_PROCESS_ID, which
`training.distributed.maybe_initialize_distributed` reads; `--cpu-devices K` gives each process K CPU devices
(JAX_PLATFORMS=cpu, --xla_force_host_platform_device_count=K; CPU collectives go through gloo). Process 0
writes to this terminal; the others' lines are prefixed with their index. When one process fails or is
killed, the others are stopped (SIGTERM, then SIGKILL after `--grace-s`), as a cluster scheduler stops a
job step; the launcher then exits with the failed process's status. SIGTERM / SIGINT to the launcher reach
every process (they save a checkpoint and stop at the same step); the launcher waits for all of them and exits
with their status (143 / 130, train.py's for a clean stop by a signal).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.training import distributed


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(base: dict, index: int, count: int, port: int, cpu_devices: int | None) -> dict:
    env = dict(base)
    env.update({distributed.ENV_COORDINATOR: f"127.0.0.1:{port}", distributed.ENV_NUM_PROCESSES: str(count),
                distributed.ENV_PROCESS_ID: str(index)})
    if cpu_devices:
        env["JAX_PLATFORMS"] = "cpu"
        flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
        env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={cpu_devices}"])
    return env


def _prefix_lines(stream, prefix: str) -> None:
    for line in iter(stream.readline, b""):
        sys.stdout.buffer.write(prefix.encode() + line)
        sys.stdout.buffer.flush()
    stream.close()


CLEAN_STOP_STATUSES = (128 + signal.SIGTERM, 128 + signal.SIGINT)  # run.exit_status of a run stopped by a signal


def _exit_status(returncode: int) -> int:
    return 128 - returncode if returncode < 0 else returncode  # killed by signal N: 128 + N, as a shell reports


def launch(command: list[str], processes: int, cpu_devices: int | None = None, port: int | None = None,
           grace_s: float = 10.0, poll_s: float = 0.2) -> int:
    """Runs `command` as `processes` JAX processes; returns 0 when all succeed, else the first failure's status."""
    if processes < 1:
        raise ValueError(f"--processes must be >= 1, got {processes}")
    if not command:
        raise ValueError("no command to launch: put it after --, e.g. -- python train.py --config configs/sim_tiny.py")
    port = port or free_port()
    children: list[subprocess.Popen] = []
    readers = []
    for index in range(processes):
        env = process_env(os.environ, index, processes, port, cpu_devices)
        if index == 0:
            children.append(subprocess.Popen(command, env=env))
        else:
            child = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            reader = threading.Thread(target=_prefix_lines, args=(child.stdout, f"[process {index}] "), daemon=True)
            reader.start()
            children.append(child)
            readers.append(reader)
    print(f"launch: {processes} processes (pids {', '.join(str(c.pid) for c in children)}), coordinator "
          f"127.0.0.1:{port}", file=sys.stderr, flush=True)

    def forward(signum, _frame):
        for child in children:
            if child.poll() is None:
                child.send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGTERM, signal.SIGINT)}
    status = 0
    try:
        while True:
            running = [c.poll() is None for c in children]  # poll() every child: it updates the returncodes
            # A process that exits 143 / 130 stopped cleanly after a signal (train.py's status, after its checkpoint):
            # the others are saving the same step and must be let finish, not stopped.
            failed = [(i, c.returncode) for i, c in enumerate(children) if c.returncode not in (None, 0)
                      and c.returncode not in CLEAN_STOP_STATUSES]
            if failed:
                # Several can fail within one poll (a peer's death ends the others at once): name them all.
                # The likelier cause gives the status: a death by signal, then an error exit, then an abort
                # (jax aborts a process whose peer is gone).
                failed.sort(key=lambda f: (2 if f[1] == -signal.SIGABRT else 1 if f[1] > 0 else 0, f[0]))
                status = _exit_status(failed[0][1])
                print("launch: " + ", ".join(f"process {i} exited with status {_exit_status(rc)}" for i, rc in failed)
                      + ("; stopping the others" if any(running) else ""), file=sys.stderr, flush=True)
                break
            if not any(running):
                status = max(c.returncode for c in children)  # 0, or the clean stop's 143 / 130
                break
            time.sleep(poll_s)
    finally:
        _stop_all(children, grace_s)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for reader in readers:
            reader.join(timeout=5)
    return status


def _stop_all(children: list[subprocess.Popen], grace_s: float) -> None:
    """SIGTERM to the running children, SIGKILL to those still running after `grace_s` (a process blocked in
    a collective with a dead peer never reaches its signal handler)."""
    running = [c for c in children if c.poll() is None]
    for child in running:
        child.terminate()
    deadline = time.monotonic() + grace_s
    for child in running:
        try:
            child.wait(timeout=max(deadline - time.monotonic(), 0))
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:
        split = argv.index("--")
        own, command = argv[:split], argv[split + 1:]
    else:
        own, command = argv, []
    parser = ArgumentParser(prog="python -m anchorvla_jax.training.launch",
                            description=__doc__.split("\n\n")[0],
                            epilog="the command follows --, e.g. -- python train.py --config ...")
    parser.add_argument("--processes", type=int, required=True, help="number of JAX processes")
    parser.add_argument("--cpu-devices", type=int, help="CPU devices per process (JAX_PLATFORMS=cpu)")
    parser.add_argument("--port", type=int, help="coordinator port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--grace-s", type=float, default=10.0,
                        help="seconds between SIGTERM and SIGKILL when stopping the processes")
    args = parser.parse_args(own)
    try:
        return launch(command, args.processes, args.cpu_devices, args.port, args.grace_s)
    except ValueError as error:
        parser.error(str(error))


if __name__ == "__main__":
    sys.exit(main())
