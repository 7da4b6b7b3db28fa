"""
Start-up of the live twin: kernels compiled ahead, a node that says where it stands, the demo.

The cold-cache tests point NUMBA_CACHE_DIR at an empty folder, so every kernel compiles in the
child process as on a fresh checkout (about a minute on the 2-core CI machine).
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from gear_twin.cli import demo
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.ros.node import TwinNode
from gear_twin.twin import kernels
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.task import Future
from std_srvs.srv import Trigger

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DOMAIN = 176


def _env(tmp_path, cold):
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), PYTHONUNBUFFERED='1')
    if cold:
        env['NUMBA_CACHE_DIR'] = str(tmp_path / 'numba_cache')
    return env


def test_node_reports_starting_then_ready_with_the_compile_time():
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    ex = SingleThreadedExecutor(context=ctx)
    helper = rclpy.create_node('startup_probe', context=ctx)
    ex.add_node(helper)
    seen = []
    helper.create_subscription(DiagnosticArray, '/diagnostics', seen.append, 100)
    node = None
    try:
        node = TwinNode(context=ctx, namespace='su', background_start=True)
        ex.add_node(node)
        states = [node.status()['state']]
        assert states[0] in ('starting', 'ready')
        future = Future()
        timer = helper.create_timer(0.01, lambda: node.status()['state'] == 'ready'
                                    and not future.done() and future.set_result(True))
        ex.spin_until_future_complete(future, timeout_sec=300)
        helper.destroy_timer(timer)
        st = node.status()
        assert st['state'] == 'ready' and st['compile_s'] > 0.0 and st['start_error'] == ''
        client = helper.create_client(Trigger, '/su/get_status')
        assert client.wait_for_service(timeout_sec=5)
        f = client.call_async(Trigger.Request())
        ex.spin_until_future_complete(f, timeout_sec=5)
        got = json.loads(f.result().message)
        assert got['state'] == 'ready' and got['compile_s'] == pytest.approx(st['compile_s'])
        end = time.monotonic() + 3.0
        while time.monotonic() < end and not any(
                kv.key == 'state' and kv.value == 'ready'
                for m in seen for s in m.status if s.name.endswith('su/gear_twin: twin')
                for kv in s.values):
            ex.spin_once(timeout_sec=0.05)
        twin = [s for m in seen for s in m.status if s.name == '/su/gear_twin: twin']
        assert twin, 'no /diagnostics twin status'
        values = {kv.key: kv.value for kv in twin[-1].values}
        assert values['state'] == 'ready' and float(values['compile_s']) > 0.0
    finally:
        if node is not None:
            node.destroy_node()
        helper.destroy_node()
        ex.shutdown()
        rclpy.shutdown(context=ctx)


def _cache_state(env):
    script = ('from gear_twin.twin import kernels; import json;'
              ' print(json.dumps(kernels.cache_state()))')
    return json.loads(subprocess.run([sys.executable, '-c', script], env=env, check=True,
                                     capture_output=True, text=True).stdout)


def test_demo_live_stage_against_an_empty_numba_cache(tmp_path, monkeypatch):
    """A fresh checkout's case: the live stage waits for the node compiling its kernels."""
    env = _env(tmp_path, cold=True)
    monkeypatch.setenv('NUMBA_CACHE_DIR', env['NUMBA_CACHE_DIR'])
    monkeypatch.setenv('ROS_DOMAIN_ID', str(DOMAIN + 1))
    cached, total = _cache_state(env)
    assert cached == 0 and total == len(kernels.ENTRY_POINTS)      # cold: nothing cached
    gs = load_gearset(default_gearset_path())
    from gear_twin.twin.drive_cycle import drive_cycle
    t, torque, speed = drive_cycle(gs, 4.0, 1000.0)
    demo._write_input_bag(tmp_path / 'in_bag', t, torque, speed)
    live_bag, counts = demo.live_stage(tmp_path / 'in_bag', '', str(default_gearset_path()),
                                       tmp_path, 2.0, 0.0)
    windows = [c for topic, c in counts.items() if topic.endswith('/window')]
    assert windows and windows[0] >= 1000          # >= 1 s of the 2 s at 1 kHz
    # The node compiled into the empty cache what its model needs (the ltca default runs the
    # pair kernels, not the single-stiffness ones; --compile-only fills them all).
    cached_after, total_after = _cache_state(env)
    assert total_after == total and 0 < cached_after <= total


def test_compile_only_fills_an_empty_cache_then_only_loads(tmp_path):
    env = _env(tmp_path, cold=True)
    cached, total = _cache_state(env)
    assert cached == 0
    first = subprocess.run([str(BIN / 'gear_twin_node'), '--compile-only'], env=env,
                           capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr
    assert 'compiling the twin kernels' in first.stdout and 'ready in' in first.stdout
    assert _cache_state(env) == [total, total]     # every entry point cached
    second = subprocess.run([str(BIN / 'gear_twin_node'), '--compile-only'], env=env,
                            capture_output=True, text=True, timeout=900)
    assert second.returncode == 0 and 'already in the numba cache' in second.stdout
    seconds = [float(r.stdout.rsplit('ready in', 1)[1].split('s')[0]) for r in (first, second)]
    assert seconds[1] < 0.5 * seconds[0]           # loading, not compiling


def test_demo_live_stage_fails_loudly_when_the_node_cannot_start(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('not: a gear set\n')
    with pytest.raises(demo.StageError, match='exited with code 2'):
        demo.live_stage(tmp_path / 'no_bag', '', str(bad), tmp_path, 1.0, 0.0)


def test_demo_exits_nonzero_with_the_failed_stage(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise demo.StageError('live node exited with code 2 before it was ready')
    monkeypatch.setattr(demo, 'live_stage', broken)
    monkeypatch.setattr(demo, '_basis', lambda gs, config, out, cache, preset: ('', None))
    rc = demo.main(['--out', str(tmp_path / 'out'), '--duration', '2', '--live-seconds', '1'])
    assert rc == 1
    err = capsys.readouterr().err
    assert 'stage 3/6 (live node) failed' in err and 'exited with code 2' in err


def test_cache_state_names_the_entry_points():
    cached, total = kernels.cache_state()
    assert total == len(kernels.ENTRY_POINTS)
    assert 0 <= cached <= total
