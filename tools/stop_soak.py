"""registration_node stopped again and again under load: every stop must exit with status 0.

    python tools/stop_soak.py --stops 100 [--weights W] [--num-points N] [--device cpu]

Each round starts the installed node (its network in its own process, the default), streams
a simulated drive's clouds to it at 10 Hz and, once the node has published odometry for a
random number of them (0-5) and a random moment later, sends it SIGINT or SIGTERM (in turn)
while the clouds keep coming. A round passes when the node exits with status 0 within
STOP_TIMEOUT_S. One line a round, then the count; exit status 1 when a round failed, with
that round's log (the node runs with faulthandler on: a crash shows its tracebacks).
"""
from __future__ import annotations

import argparse
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

READY_TIMEOUT_S = 300.0
STOP_TIMEOUT_S = 30.0
FRAMES = 30  # of the simulated drive, played forwards and backwards
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class CloudStream:
    """Clouds of a simulated drive published at 10 Hz on a thread, until ``close``."""

    def __init__(self, client, clouds):
        from hregnet_ros.harness.bench_node import FRAME_PERIOD_S

        self._client, self._clouds, self._period_s = client, clouds, FRAME_PERIOD_S
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._publish, name="cloud-stream")
        self._thread.start()

    def _publish(self) -> None:
        from hregnet_ros.harness.bench_node import back_and_forth

        index = 0
        while not self._closing.wait(self._period_s):
            self._client.points_pub.publish(back_and_forth(self._clouds, index))
            index += 1

    def close(self) -> None:
        """Stop publishing."""
        self._closing.set()
        self._thread.join()


def stop_round(client, ros_args: list[str], signum: int, rng: random.Random) -> tuple[bool, str]:
    """One start and stop of the node while ``client`` streams clouds -> (passed, detail)."""
    from hregnet_ros.harness.client import start_node
    from hregnet_ros.harness.process import ros_environment

    with tempfile.NamedTemporaryFile("w+", prefix="stop_soak_", suffix=".log") as log:
        proc = start_node(ros_args, log, env=dict(ros_environment(), PYTHONFAULTHANDLER="1"))
        try:
            client.wait(lambda: "ready:" in Path(log.name).read_text() or proc.poll() is not None,
                        READY_TIMEOUT_S, "the node's start-up line")
            if proc.poll() is not None:
                return False, f"exited before it was ready ({proc.returncode})\n" + \
                    Path(log.name).read_text()
            published, wanted = len(client.odom), rng.randint(0, 5)
            client.wait(lambda: len(client.odom) >= published + wanted or proc.poll() is not None,
                        READY_TIMEOUT_S, f"odometry of {wanted} scans")
            time.sleep(rng.uniform(0.0, 0.3))
            sent_s = time.monotonic()
            proc.send_signal(signum)
            try:
                code = proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                return False, f"still running {STOP_TIMEOUT_S:.0f} s after the signal\n" + \
                    Path(log.name).read_text()
            detail = (f"{len(client.odom) - published} odometry messages, exit {code} "
                      f"{time.monotonic() - sent_s:.1f} s after the signal")
            return code == 0, detail if code == 0 else detail + "\n" + Path(log.name).read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Run the soak; -> exit status (1 when a stop failed)."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stops", type=int, default=100)
    parser.add_argument("--weights", default=None, help="default: the shipped weights")
    parser.add_argument("--num-points", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from hregnet_ros.harness.bench_node import BASE_FRAME_ARGS, simulated_clouds
    from hregnet_ros.harness.client import NodeClient

    # reliable, as bench-node: Fast DDS's default transports lose big best-effort clouds
    ros_args = ["-p", f"device:={args.device}", "-p", "qos:=reliable", *BASE_FRAME_ARGS]
    ros_args += ["-p", f"weights:={args.weights}"] if args.weights else []
    ros_args += ["-p", f"num_points:={args.num_points}"] if args.num_points else []
    rng = random.Random(args.seed)
    # no rclpy signal handler: a Ctrl-C or SIGTERM of the soak is a KeyboardInterrupt, and the
    # cleanup (the round's node, the stream, the client) runs before the context shuts down
    signal.signal(signal.SIGTERM, _interrupt)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    client = NodeClient()
    stream = CloudStream(client, simulated_clouds(FRAMES, None))
    passed = 0
    try:
        for k in range(args.stops):
            signum = SIGNALS[k % len(SIGNALS)]
            ok, detail = stop_round(client, ros_args, signum, rng)
            passed += ok
            print(f"stop {k + 1}/{args.stops} ({signal.Signals(signum).name}): "
                  f"{'ok' if ok else 'FAILED'}: {detail}", flush=True)
    finally:
        stream.close()
        client.close()
        rclpy.try_shutdown()
    print(f"{passed} of {args.stops} stops exited with status 0")
    return 0 if passed == args.stops else 1


if __name__ == "__main__":
    sys.exit(main())
