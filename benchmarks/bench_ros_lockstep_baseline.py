#!/usr/bin/env python3
"""
Bare-rclpy lock-step baseline: world <-> N learners in separate processes.

Topology (one OS process each, Fast DDS, reliable QoS, depth 10)::

    world --/bench/step (Float64MultiArray, 16 doubles)--> learner_k
    world <--/bench/robot_k/action (Int64MultiArray, 4 ints)-- learner_k

The world publishes step ``s`` only after *every* learner has answered step
``s - 1`` (strict lock-step), so rounds/s measures the full round-trip cost of
the middleware + executor, which is the ceiling for the real ROS graph.

Run it directly to measure both executors in the same run::

    python benchmarks/bench_ros_lockstep_baseline.py [--duration 5]

Reuse from another benchmark (e.g. the ROS-graph benchmark's baseline)::

    from benchmarks.bench_ros_lockstep_baseline import measure_lockstep
    result = measure_lockstep('events', duration_s=5.0, n_learners=2)
    print(result['rounds_per_s'])

Each process must run under the venv interpreter holding the ROS wheels; the
full environment is passed to the children (the ROS-wheels bootstrapper needs
``LD_LIBRARY_PATH`` and ``_ROS_WHEELS_BOOTSTRAP_COMPLETE`` to stay
consistent). A private ``ROS_DOMAIN_ID`` and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` isolate the run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

EXECUTORS = ('single', 'events')
STEP_TOPIC = '/bench/step'
ACTION_TOPIC = '/bench/robot_{k}/action'
STOP_MARKER = -1.0
RESULT_PREFIX = 'BENCH_RESULT '


# -- helpers shared by both roles ----------------------------------------------
def _qos():
    """Reliable, volatile, keep-last-10 QoS used on every topic."""
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                           ReliabilityPolicy)
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE,
                      history=HistoryPolicy.KEEP_LAST, depth=10)


def make_executor(kind: str):
    """Return a fresh ``SingleThreadedExecutor`` or ``EventsExecutor`` for ``kind`` in :data:`EXECUTORS`."""
    if kind == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor()
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    raise ValueError(f'unknown executor {kind!r}; choose from {EXECUTORS}')


def spin_until_done(executor, future, timeout_s: float | None = None) -> None:
    """
    ``spin_until_future_complete`` that is safe for both executors.

    rclpy 7.1.x's ``EventsExecutor.spin_until_future_complete`` never returns
    with ``timeout_sec=None`` (busy, and deaf to SIGINT/SIGTERM) and returns
    at once for a negative timeout, so always pass a finite timeout.
    """
    executor.spin_until_future_complete(
        future, timeout_sec=1e9 if timeout_s is None else timeout_s)


def bench_env(domain_id: int, base: dict | None = None) -> dict:
    """
    Return a full copy of ``base`` (default ``os.environ``) with an isolated DDS domain.

    ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` are set.
    """
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def default_domain_id() -> int:
    """Return a domain id in 101..200 derived from the pid (valid for Fast DDS)."""
    return 101 + os.getpid() % 100


# -- world role ----------------------------------------------------------------
def run_world(executor_kind: str, n_learners: int, duration_s: float,
              warmup_s: float, payload_len: int,
              match_timeout_s: float) -> dict:
    """
    World process body: drive the lock-step loop and return statistics.

    Waits until every learner's step subscription and action publisher are
    matched, runs ``warmup_s`` of uncounted rounds, then counts rounds for
    ``duration_s``. A watchdog re-sends the current step if a round stalls for
    more than 1 s (only expected right after matching; counted as
    ``resends``). Finally broadcasts a stop marker.
    """
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray, Int64MultiArray

    rclpy.init()
    node = Node('bench_world')
    qos = _qos()
    pub = node.create_publisher(Float64MultiArray, STEP_TOPIC, qos)
    state = {
        'step': -1, 'pending': set(), 'started': False, 'done': False,
        'last_progress': 0.0, 'resends': 0, 't_measure': None,
        'step_at_measure': 0, 't_round_start': 0.0, 'round_times': [],
        't_end': None, 'step_at_end': 0,
    }
    msg = Float64MultiArray()
    filler = [float(i) * 0.5 for i in range(payload_len - 1)]
    done_future = rclpy.task.Future()

    def publish_step() -> None:
        msg.data = [float(state['step'])] + filler
        pub.publish(msg)

    def next_round(now: float) -> None:
        if state['t_measure'] is not None:
            state['round_times'].append(now - state['t_round_start'])
            if now - state['t_measure'] >= duration_s:
                state['t_end'] = now
                state['step_at_end'] = state['step']
                finish()
                return
        elif now - state['t_start'] >= warmup_s:
            state['t_measure'] = now
            state['step_at_measure'] = state['step']
        state['step'] += 1
        state['pending'] = set(range(n_learners))
        state['last_progress'] = now
        state['t_round_start'] = now
        publish_step()

    def finish() -> None:
        state['done'] = True
        msg.data = [STOP_MARKER] + filler
        for _ in range(3):
            pub.publish(msg)
        if not done_future.done():
            done_future.set_result(True)

    def make_cb(k: int):
        def on_action(reply: Int64MultiArray) -> None:
            if state['done'] or reply.data[0] != state['step']:
                return  # stale or duplicate reply
            state['pending'].discard(k)
            if not state['pending']:
                next_round(time.perf_counter())
        return on_action

    subs = [node.create_subscription(Int64MultiArray,
                                     ACTION_TOPIC.format(k=k), make_cb(k),
                                     qos)
            for k in range(n_learners)]
    t_wait = time.perf_counter()

    def on_timer() -> None:
        now = time.perf_counter()
        if not state['started']:
            matched = (pub.get_subscription_count() >= n_learners
                       and all(s.get_publisher_count() >= 1 for s in subs))
            if matched:
                state['started'] = True
                state['t_start'] = now
                state['match_s'] = now - t_wait
                next_round(now)
            elif now - t_wait > match_timeout_s:
                state['error'] = (
                    f'not matched after {match_timeout_s} s: '
                    f'{pub.get_subscription_count()} step subscribers, '
                    f'{[s.get_publisher_count() for s in subs]} publishers')
                finish()
        elif not state['done'] and now - state['last_progress'] > 1.0:
            state['resends'] += 1
            state['last_progress'] = now
            publish_step()

    timer = node.create_timer(0.01, on_timer)
    executor = make_executor(executor_kind)
    executor.add_node(node)
    try:
        spin_until_done(executor, done_future,
                        match_timeout_s + warmup_s + duration_s + 30.0)
        # let the stop marker go out before tearing down
        t_flush = time.perf_counter() + 0.3
        while time.perf_counter() < t_flush:
            executor.spin_once(timeout_sec=0.05)
    finally:
        timer.cancel()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()

    if 'error' in state:
        return {'error': state['error']}
    if state['t_end'] is None:
        return {'error': 'benchmark did not finish in time',
                'step': state['step'], 'resends': state['resends'],
                'started': state['started']}
    rounds = state['step_at_end'] - state['step_at_measure']
    elapsed = state['t_end'] - state['t_measure']
    times_us = sorted(t * 1e6 for t in state['round_times'])
    return {
        'executor': executor_kind,
        'n_learners': n_learners,
        'payload_doubles': payload_len,
        'rounds': rounds,
        'elapsed_s': round(elapsed, 4),
        'rounds_per_s': round(rounds / elapsed, 1),
        'round_us_mean': round(statistics.fmean(times_us), 1),
        'round_us_p50': round(times_us[len(times_us) // 2], 1),
        'round_us_p99': round(times_us[int(len(times_us) * 0.99)], 1),
        'match_s': round(state['match_s'], 3),
        'resends': state['resends'],
    }


# -- learner role --------------------------------------------------------------
def run_learner(executor_kind: str, index: int, action_len: int) -> None:
    """
    Run a learner process: answer every step until the stop marker arrives.

    Each answer has ``action_len`` ints, the step number first.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray, Int64MultiArray

    rclpy.init()
    node = Node(f'bench_learner_{index}')
    qos = _qos()
    pub = node.create_publisher(Int64MultiArray,
                                ACTION_TOPIC.format(k=index), qos)
    reply = Int64MultiArray()
    done_future = rclpy.task.Future()

    def on_step(step: Float64MultiArray) -> None:
        s = step.data[0]
        if s == STOP_MARKER:
            if not done_future.done():
                done_future.set_result(True)
            return
        s = int(s)
        reply.data = [s] + [(s + j) % 5 for j in range(1, action_len)]
        pub.publish(reply)

    node.create_subscription(Float64MultiArray, STEP_TOPIC, on_step, qos)
    executor = make_executor(executor_kind)
    executor.add_node(node)
    try:
        spin_until_done(executor, done_future)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


# -- orchestration (importable) ------------------------------------------------
def measure_lockstep(executor: str = 'single', duration_s: float = 5.0,
                     n_learners: int = 2, domain_id: int | None = None,
                     payload_len: int = 16, action_len: int = 4,
                     warmup_s: float = 0.5, match_timeout_s: float = 20.0,
                     python: str | None = None,
                     env: dict | None = None) -> dict:
    """
    Run one world + ``n_learners`` learner processes and return stats.

    :param executor: ``'single'`` (SingleThreadedExecutor) or ``'events'``
        (rclpy.experimental.EventsExecutor), used in every process.
    :param domain_id: ROS_DOMAIN_ID for this run (default: pid-derived).
    :param python: interpreter for the children (default
        ``sys.executable``, i.e. the venv with the ROS wheels).
    :param env: base environment (default ``os.environ``), copied whole.
    :returns: dict with ``rounds_per_s``, ``rounds``, ``elapsed_s``,
        ``round_us_mean/p50/p99``, ``match_s``, ``resends``; raises
        ``RuntimeError`` with the children's output on failure.
    """
    if executor not in EXECUTORS:
        raise ValueError(f'unknown executor {executor!r}')
    python = python or sys.executable
    domain_id = default_domain_id() if domain_id is None else domain_id
    child_env = bench_env(domain_id, env)
    script = str(Path(__file__).resolve())
    common = ['--executor', executor]
    learners = [
        subprocess.Popen(
            [python, script, '--role', 'learner', '--index', str(k),
             '--action-len', str(action_len)] + common,
            env=child_env, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for k in range(n_learners)]
    world = subprocess.Popen(
        [python, script, '--role', 'world', '--learners', str(n_learners),
         '--duration', str(duration_s), '--warmup', str(warmup_s),
         '--payload-len', str(payload_len),
         '--match-timeout', str(match_timeout_s)] + common,
        env=child_env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    limit = match_timeout_s + warmup_s + duration_s + 60.0
    try:
        world_out, _ = world.communicate(timeout=limit)
    except subprocess.TimeoutExpired:
        world.kill()
        world_out, _ = world.communicate()
    learner_out = []
    for p in learners:
        try:
            out, _ = p.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
            out, _ = p.communicate()
        learner_out.append(out)
    result = None
    for line in world_out.splitlines():
        if line.startswith(RESULT_PREFIX):
            result = json.loads(line[len(RESULT_PREFIX):])
    if result is None or 'error' in result or world.returncode != 0:
        raise RuntimeError(
            f'lock-step benchmark ({executor}) failed: rc={world.returncode} '
            f'result={result}\n--- world ---\n{world_out}\n'
            + '\n'.join(f'--- learner_{k} ---\n{o}'
                        for k, o in enumerate(learner_out)))
    result['domain_id'] = domain_id
    return result


def main(argv: list[str] | None = None) -> int:
    """CLI: orchestrate both executors, or act as one role (internal)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--role', choices=('all', 'world', 'learner'),
                    default='all')
    ap.add_argument('--executor', choices=EXECUTORS + ('both',),
                    default='both')
    ap.add_argument('--duration', type=float, default=5.0)
    ap.add_argument('--warmup', type=float, default=0.5)
    ap.add_argument('--learners', type=int, default=2)
    ap.add_argument('--index', type=int, default=0)
    ap.add_argument('--payload-len', type=int, default=16)
    ap.add_argument('--action-len', type=int, default=4)
    ap.add_argument('--match-timeout', type=float, default=20.0)
    ap.add_argument('--domain-id', type=int, default=None)
    ap.add_argument('--json', action='store_true',
                    help='print one JSON object with all results')
    args = ap.parse_args(argv)

    if args.role == 'world':
        result = run_world(args.executor, args.learners, args.duration,
                           args.warmup, args.payload_len, args.match_timeout)
        print(RESULT_PREFIX + json.dumps(result), flush=True)
        return 0 if 'error' not in result else 1
    if args.role == 'learner':
        run_learner(args.executor, args.index, args.action_len)
        return 0

    kinds = EXECUTORS if args.executor == 'both' else (args.executor,)
    base_domain = (default_domain_id() if args.domain_id is None
                   else args.domain_id)
    results = {}
    for i, kind in enumerate(kinds):
        results[kind] = measure_lockstep(
            kind, args.duration, args.learners,
            domain_id=base_domain + i, payload_len=args.payload_len,
            action_len=args.action_len, warmup_s=args.warmup,
            match_timeout_s=args.match_timeout)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        names = {'single': 'SingleThreadedExecutor',
                 'events': 'EventsExecutor (rclpy.experimental)'}
        print(f'lock-step world<->{args.learners} learners, 3 processes, '
              f'{args.payload_len} doubles / {args.action_len} ints, '
              f'reliable depth 10, {args.duration:g} s each')
        for kind, r in results.items():
            print(f'  {names[kind]:38s} {r["rounds_per_s"]:9.1f} rounds/s  '
                  f'(round p50 {r["round_us_p50"]:.0f} us, '
                  f'p99 {r["round_us_p99"]:.0f} us, {r["rounds"]} rounds, '
                  f'resends {r["resends"]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
