#!/usr/bin/env python
"""Latency of the ROS 2 node (msm-ros2) on the CPU: from publishing a colour + depth pair to
receiving its ``~/label``, in one process over the loopback (rclpy, Fast DDS).

    python bench/bench_deploy_ros.py                         # 480 x 640 frames, 2 threads
    python bench/bench_deploy_ros.py --frames 5 --stream-seconds 2

The frames are generated RGB-D tabletop scenes (msm_plugin.scenegen) as a RealSense
driver would publish them: bgr8 colour, 16UC1 millimetre depth aligned to it, camera_info.
The node runs the shipped model at its own input size (240 x 320) unless --input-size.

Rows:
  one at a time  publish a pair, wait for its label, repeat (--frames): the node's latency;
  stream         pairs at --rate Hz for --stream-seconds: the latency of the labels that come
                 out, and how many pairs the queue of one dropped for a newer one.
"node" is the node's own share (pair complete -> outputs published); "publish -> label"
adds the transport both ways and the test subscriber. Medians and maxima in milliseconds.
"""
import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ms(values):
    v = [x * 1e3 for x in values]
    return (f"{statistics.median(v):8.0f} {max(v):8.0f}" if v else f"{'-':>8} {'-':>8}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"), help="frame size")
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"),
                   help="model input size (default: the config's)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--frames", type=int, default=10, help="pairs in the one-at-a-time row (after 1 warm-up)")
    p.add_argument("--rate", type=float, default=30.0, help="pairs per second in the stream row")
    p.add_argument("--stream-seconds", type=float, default=3.0)
    p.add_argument("--domain-id", type=int, default=60 + os.getpid() % 40,
                   help="ROS domain of the benchmark's private graph (default: one from the process id)")
    args = p.parse_args()

    from msm_plugin.inference import Predictor
    from msm_plugin.ros.loopback import LoopbackGraph, make_frame

    torch.set_num_threads(args.threads)
    h, w = args.size
    bgr, depth_mm, camera = make_frame(0, height=h, width=w)
    predictor = Predictor(input_size=tuple(args.input_size) if args.input_size else None)
    rows = []
    with LoopbackGraph(predictor, domain_id=args.domain_id, namespace="/bench", reliable=False,
                       num_threads=args.threads) as g:
        g.publish_camera_info(camera, h, w)
        sec = 1_000_000_000

        def one(k: int) -> float:
            t0 = time.monotonic()
            g.publish_pair(bgr, depth_mm, k * sec)
            g.wait_until(lambda: g.label_at(k * sec) is not None, what=f"label {k}")
            return g.arrived["label"][-1] - t0

        one(1)  # warm-up
        e2e = [one(2 + k) for k in range(args.frames)]
        g.wait_until(lambda: g.node.stats.segmented == 1 + args.frames, what="the node's stats")
        rows.append(("one at a time", args.frames, len(e2e), 0, list(g.node.stats.latencies)[-len(e2e):], e2e))

        s0 = (g.node.stats.pairs, g.node.stats.dropped, g.node.stats.segmented, len(g.labels()))
        published = {}
        period, start, k = 1.0 / args.rate, time.monotonic(), 0
        while time.monotonic() - start < args.stream_seconds:
            t = (1000 + k) * sec
            published[t] = time.monotonic()
            g.publish_pair(bgr, depth_mm, t)
            k += 1
            time.sleep(max(0.0, start + k * period - time.monotonic()))
        last = max(published)
        g.wait_until(lambda: g.label_at(last) is not None, what="the stream's last label")
        with g._cond:
            labels = list(zip(g.received["label"], g.arrived["label"]))[s0[3]:]
        e2e = [t_arr - published[m.header.stamp.sec * sec + m.header.stamp.nanosec] for m, t_arr in labels]
        st = g.node.stats
        g.wait_until(lambda: st.segmented + st.dropped == st.pairs, what="the node's stats")
        rows.append((f"stream {args.rate:g} Hz", st.pairs - s0[0], len(labels), st.dropped - s0[1],
                     list(st.latencies)[-(st.segmented - s0[2]):], e2e))

    size = predictor.input_size or (h, w)
    print(f"msm-ros2 latency: frames {w}x{h} (bgr8 + 16UC1 + camera_info), model input {size[1]}x{size[0]}, "
          f"shipped model, torch {torch.__version__}, {args.threads} thread(s)")
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical cores visible)")
    print(f"{'row':<16} {'pairs':>5} {'labels':>6} {'dropped':>7} {'node med':>8} {'node max':>8} "
          f"{'e2e med':>8} {'e2e max':>8}")
    for name, pairs, labels, dropped, node, e2e in rows:
        print(f"{name:<16} {pairs:>5} {labels:>6} {dropped:>7} {_ms(node)} {_ms(e2e)}")
    print("node: pair complete -> outputs published; e2e: publish -> ~/label received (ms)")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
