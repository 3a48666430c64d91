#!/usr/bin/env python3
"""
Measure how fast a Fast DDS subscriber notices a SIGKILLed publisher process.

The measuring process owns a subscription; a child process publishes at
20 Hz. Once the subscription has received messages and reports the writer
alive, the child is SIGKILLed and two latencies are measured from the kill:

* ``liveliness_s``: time until the ``liveliness`` event callback
  (``SubscriptionEventCallbacks(liveliness=...)``) reports
  ``not_alive_count_change > 0`` -- needs QoS liveliness AUTOMATIC with a
  finite ``lease_duration`` on both ends;
* ``unmatched_s``: time until ``subscription.get_publisher_count()`` drops to
  0 (polled every 5 ms; the ``matched`` event callback fires at the same time
  within a millisecond).

Usage::

    python benchmarks/bench_dead_peer_detection.py [--trials 5]
        [--leases 1.0,0.5] [--no-liveliness-trials 1]

``--no-liveliness-trials`` adds runs with default QoS (no lease), where only
the matched count can reveal the dead peer.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time

TOPIC = '/bench/heartbeat'


def _qos(lease_s: float | None):
    """Reliable keep-last-10 QoS; AUTOMATIC liveliness if ``lease_s``."""
    from rclpy.duration import Duration
    from rclpy.qos import LivelinessPolicy, QoSProfile, ReliabilityPolicy
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    if lease_s is not None:
        qos.liveliness = LivelinessPolicy.AUTOMATIC
        qos.liveliness_lease_duration = Duration(seconds=lease_s)
    return qos


def run_publisher(lease_s: float | None) -> None:
    """Child role: publish a counter at 20 Hz until killed."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import Int64
    rclpy.init()
    node = rclpy.create_node('dead_peer_pub')
    pub = node.create_publisher(Int64, TOPIC, _qos(lease_s))
    msg = Int64()

    def tick() -> None:
        msg.data += 1
        pub.publish(msg)

    node.create_timer(0.05, tick)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def measure(lease_s: float | None, trials: int, timeout_s: float,
            env: dict, kill_signal: int = signal.SIGKILL) -> list[dict]:
    """
    Run ``trials`` kill experiments; return one dict per trial.

    ``kill_signal`` defaults to SIGKILL (a crash); SIGINT measures a clean
    shutdown for comparison.
    """
    import rclpy
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Int64

    rclpy.init()
    node = rclpy.create_node('dead_peer_sub')
    ev = {'received': 0, 'alive': 0, 'lost_at': None, 'matched_drop_at': None,
          't_kill': None}

    def on_liveliness(info) -> None:
        ev['alive'] = info.alive_count
        if info.not_alive_count_change > 0 and ev['lost_at'] is None:
            ev['lost_at'] = time.monotonic()

    def on_matched(info) -> None:
        # status events coalesce, so only trust "count is now 0 after kill"
        if (ev['t_kill'] is not None and info.current_count == 0
                and ev['matched_drop_at'] is None):
            ev['matched_drop_at'] = time.monotonic()

    def on_msg(_msg) -> None:
        ev['received'] += 1

    sub = node.create_subscription(
        Int64, TOPIC, on_msg, _qos(lease_s),
        event_callbacks=SubscriptionEventCallbacks(
            liveliness=on_liveliness, matched=on_matched))
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    results = []
    lease_arg = [] if lease_s is None else ['--lease', str(lease_s)]
    try:
        for trial in range(trials):
            ev.update(received=0, lost_at=None, matched_drop_at=None,
                      t_kill=None)
            child = subprocess.Popen(
                [sys.executable, os.path.abspath(__file__), '--role', 'pub']
                + lease_arg, env=env, stdin=subprocess.DEVNULL)
            t0 = time.monotonic()
            while (ev['received'] < 5 or sub.get_publisher_count() < 1
                   or (lease_s is not None and ev['alive'] < 1)):
                executor.spin_once(timeout_sec=0.01)
                if time.monotonic() - t0 > 30:
                    child.kill()
                    raise RuntimeError('publisher never became alive')
            t_kill = ev['t_kill'] = time.monotonic()
            os.kill(child.pid, kill_signal)
            unmatched_at = None
            while time.monotonic() - t_kill < timeout_s:
                executor.spin_once(timeout_sec=0.005)
                if unmatched_at is None and sub.get_publisher_count() == 0:
                    unmatched_at = time.monotonic()
                if unmatched_at is not None and (
                        lease_s is None or ev['lost_at'] is not None):
                    break
            t_extra = time.monotonic() + 0.2  # let pending events run
            while time.monotonic() < t_extra:
                executor.spin_once(timeout_sec=0.01)
            child.wait()

            def rel(t):
                return None if t is None else round(t - t_kill, 3)
            results.append({
                'lease_s': lease_s, 'trial': trial,
                'liveliness_s': rel(ev['lost_at']),
                'unmatched_s': rel(unmatched_at),
                'matched_event_s': rel(ev['matched_drop_at']),
            })
            print(json.dumps(results[-1]), flush=True)
            # wait until the graph is clean before the next trial
            t_clean = time.monotonic()
            while (sub.get_publisher_count() > 0
                   and time.monotonic() - t_clean < timeout_s):
                executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return results


def _summary(values) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return 'never (within timeout)'
    missing = len(values) - len(vals)
    text = (f'median {statistics.median(vals):.3f} s, '
            f'min {min(vals):.3f}, max {max(vals):.3f} (n={len(vals)})')
    return text + (f', {missing} timed out' if missing else '')


def main(argv=None) -> int:
    """CLI entry point (also the child 'pub' role)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--role', choices=('measure', 'pub'), default='measure')
    ap.add_argument('--lease', type=float, default=None)
    ap.add_argument('--leases', default='1.0',
                    help='comma-separated lease durations to measure')
    ap.add_argument('--trials', type=int, default=5)
    ap.add_argument('--no-liveliness-trials', type=int, default=1)
    ap.add_argument('--timeout', type=float, default=30.0)
    ap.add_argument('--signal', default='KILL',
                    help='signal sent to the publisher (KILL: crash, '
                         'INT: clean shutdown)')
    ap.add_argument('--domain-id', type=int,
                    default=201 + os.getpid() % 30)
    args = ap.parse_args(argv)
    if args.role == 'pub':
        run_publisher(args.lease)
        return 0

    # the measuring process itself must use the same isolated domain
    os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env = dict(os.environ)
    kill_signal = signal.Signals['SIG' + args.signal.upper().removeprefix(
        'SIG')]
    all_results = {}
    for lease in [float(x) for x in args.leases.split(',') if x]:
        all_results[f'lease {lease:g} s'] = measure(
            lease, args.trials, args.timeout, env, kill_signal)
    if args.no_liveliness_trials:
        all_results['no liveliness QoS'] = measure(
            None, args.no_liveliness_trials, args.timeout, env, kill_signal)
    print(f'\n{kill_signal.name} to the publisher -> subscriber notices:')
    for label, res in all_results.items():
        print(f'  {label}:')
        if res[0]['lease_s'] is not None:
            print('    liveliness lost event : '
                  + _summary([r['liveliness_s'] for r in res]))
        print('    publisher_count -> 0   : '
              + _summary([r['unmatched_s'] for r in res]))
    return 0


if __name__ == '__main__':
    sys.exit(main())
