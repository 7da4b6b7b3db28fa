"""
Open a gear_twin rerun recording in rerun's own web viewer, in headless Chromium, as a user would.

    .venv/bin/python bench/viewer_browser.py [out/demo/twin.rrd] [--out out/viewer_browser]

Serves the recording with `rerun --serve-web` bound to 127.0.0.1, opens the web viewer in
headless Chromium (Debian's `chromium`, WebGL2 on SwiftShader; installed with apt-get when
absent and running as root), waits until the viewer has loaded the recording (its screen stops
changing), and saves screenshots into the output folder:
- `default.png`: the recording's own (default) blueprint, time cursor at the end;
- `peak_3d.png`: then, in the same page, the 3D view and its colour scale at the resonance peak
  (the surface update that covers the largest dynamic factor): a blueprint sent through the
  server's gRPC proxy as an SDK would, made active for the open recording (a blueprint cannot
  set the time cursor: a 0.5 ms time selection at the peak, played in a loop, holds it there).
The last line is `viewer_browser: loaded_s=<s> screenshots=<n>` (loaded_s: seconds from opening
the page to the loaded default view; it depends on the machine's load, see `uptime`).

Chromium is driven over the DevTools protocol with the small websocket client below (stdlib
only). Everything listens on 127.0.0.1 only; the processes started here are stopped at the end.
"""

import argparse
import base64
import hashlib
import json
import os
from pathlib import Path
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


class DevTools:
    """A minimal websocket client for one Chromium DevTools target (RFC 6455, text frames)."""

    def __init__(self, ws_url, timeout=300.0):
        parts = urllib.parse.urlsplit(ws_url)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f'GET {parts.path} HTTP/1.1\r\nHost: {parts.netloc}\r\n'
                           'Upgrade: websocket\r\nConnection: Upgrade\r\n'
                           f'Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n')
                          .encode())
        head = b''
        while b'\r\n\r\n' not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f'{ws_url}: closed during the websocket handshake')
            head += chunk
        head, self._buffer = head.split(b'\r\n\r\n', 1)
        accept = base64.b64encode(hashlib.sha1(
            (key + '258EAFA5-E914-47DA-95CA-C5AB0DC85B11').encode()).digest()).decode()
        if b' 101 ' not in head.split(b'\r\n')[0] or accept.encode() not in head:
            raise ConnectionError(f'{ws_url}: websocket handshake refused: {head[:200]!r}')
        self._id = 0

    def _read(self, n):
        while len(self._buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError('DevTools websocket closed')
            self._buffer += chunk
        out, self._buffer = self._buffer[:n], self._buffer[n:]
        return out

    def _send(self, text):
        data = text.encode()
        mask = os.urandom(4)
        n = len(data)
        if n < 126:
            header = struct.pack('!BB', 0x81, 0x80 | n)
        elif n < 1 << 16:
            header = struct.pack('!BBH', 0x81, 0x80 | 126, n)
        else:
            header = struct.pack('!BBQ', 0x81, 0x80 | 127, n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(header + mask + masked)

    def _message(self):
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack('!H', self._read(2))[0]
            elif n == 127:
                n = struct.unpack('!Q', self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            opcode = b0 & 0x0F
            if opcode == 0x8:
                raise ConnectionError('DevTools websocket closed by Chromium')
            if opcode in (0x9, 0xA):               # ping / pong: not part of a message
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b''.join(parts).decode()

    def call(self, method, **params):
        """Send a command and return its result (events arriving meanwhile are skipped)."""
        self._id += 1
        self._send(json.dumps({'id': self._id, 'method': method, 'params': params}))
        while True:
            reply = json.loads(self._message())
            if reply.get('id') == self._id:
                if 'error' in reply:
                    raise RuntimeError(f'{method}: {reply["error"]}')
                return reply.get('result', {})

    def close(self):
        self.sock.close()


def _signal_group(proc, sig):
    """Send sig to the process group this script started proc in (if it still exists)."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _pixels(png):
    """Decode PNG bytes into an (H, W, C) array."""
    import io
    from matplotlib import image
    return image.imread(io.BytesIO(png), format='png')


def free_port():
    """Return a TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def wait_port(port, timeout):
    """Wait until something listens on 127.0.0.1:port; raise after timeout s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection(('127.0.0.1', port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f'nothing listens on 127.0.0.1:{port} after {timeout:.0f} s')


def find_chromium():
    """Return the chromium executable, installing Debian's package when absent (root only)."""
    for name in ('chromium', 'chromium-browser'):
        path = shutil.which(name)
        if path:
            return path
    if os.geteuid() != 0:
        sys.exit('viewer_browser: chromium is not installed; run `apt-get install -y chromium`'
                 ' as root (or run this script as root to have it installed)')
    print('viewer_browser: installing chromium (apt-get) ...', flush=True)
    subprocess.run(['apt-get', 'install', '-y', '--no-install-recommends', 'chromium'],
                   check=True, env=dict(os.environ, DEBIAN_FRONTEND='noninteractive'))
    return shutil.which('chromium')


def peak_stamp(path):
    """
    Return (stamp s, K) of the largest dynamic factor of a twin recording.

    The stamp is moved to the first surface update at or after the peak sample: that update's
    colours are the peak over an interval that holds it.
    """
    from rerun.chunk import RrdReader
    t_k, k, t_mesh = [], [], []
    for chunk in RrdReader(str(path)).stream():
        entity = chunk.entity_path.lstrip('/')
        if chunk.is_static or 'stamp' not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        stamps = batch.column('stamp').cast('int64').to_numpy()
        if entity == 'series/dynamic_factor':
            t_k.append(stamps)
            k.append(batch.column('Scalars:scalars').flatten().to_numpy())
        elif entity == 'world/pinion/rotor/surface':
            t_mesh.append(stamps)
    if not k:
        sys.exit(f'viewer_browser: {path} has no series/dynamic_factor: not a twin recording')
    t_k, k = np.concatenate(t_k), np.concatenate(k)
    i = int(np.argmax(k))
    peak = int(t_k[i])
    if t_mesh:
        t_mesh = np.sort(np.concatenate(t_mesh))
        j = min(int(np.searchsorted(t_mesh, peak)), t_mesh.size - 1)
        peak = int(t_mesh[j])
    return peak * 1e-9, float(k[i])


def peak_blueprint(path, t_peak):
    """
    Return the blueprint of the peak screenshot: the 3D view and its colour scale, at t_peak.

    A blueprint cannot set the time cursor: a 0.5 ms time selection starting at the peak's
    surface update, played in a loop, holds the cursor there (no other update lies in it).
    Played fast (x100): a cursor past the selection's end wraps to its start at once, not
    after a minute of real-time play (slower still at the few frames per second of a software
    renderer). The time panel is hidden: its moving cursor would be the only change on screen.
    """
    import rerun.blueprint as rrb
    from gear_twin.viz.series import TIMELINE
    from rerun.chunk import RrdReader
    reader = RrdReader(str(path))
    title = 'Gears'
    for store in reader.blueprints()[-1:]:
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            if 'ViewBlueprint:display_name' in batch.schema.names:
                name = batch.column('ViewBlueprint:display_name').to_pylist()[0][0]
                if name.startswith('Gears'):
                    title = name
    ns = int(round(t_peak * 1e9))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin='world', name=title),
                       rrb.Spatial2DView(origin='legend/von_mises', name='MPa'),
                       column_shares=[5, 1]),
        rrb.TimePanel(timeline=TIMELINE, play_state='playing', loop_mode='selection',
                      playback_speed=100.0,
                      time_selection=rrb.components.AbsoluteTimeRange(ns, ns + 500_000),
                      state='hidden'),
        rrb.BlueprintPanel(state='collapsed'), rrb.SelectionPanel(state='collapsed'),
        collapse_panels=False)


def send_blueprint(url, path, blueprint):
    """
    Make blueprint the active one of the recording open in the web viewer.

    Sent like an SDK's blueprint through the server's gRPC proxy (the viewer forwards it to
    the recording of the same application and recording id); no data is sent.
    """
    import rerun as rr
    from rerun.chunk import RrdReader
    store = RrdReader(str(path)).recordings()[0]
    rec = rr.RecordingStream(store.application_id, recording_id=store.recording_id,
                             send_properties=False)
    rec.connect_grpc(url)
    rec.send_blueprint(blueprint, make_active=True, make_default=False)
    rec.flush(timeout_sec=30.0)
    rec.disconnect()


class Session:
    """`rerun --serve-web` of some files and a headless Chromium page on it."""

    def __init__(self, files, chromium, size, log_dir, name, progress=False):
        self.grpc, self.web, self.cdp = free_port(), free_port(), free_port()
        self.progress = Path(log_dir) / f'{name}_loading.png' if progress else None
        self.procs = []
        self.logs = []
        rerun = [sys.executable, '-m', 'rerun_cli', '--serve-web', '--bind', '127.0.0.1',
                 '--port', str(self.grpc), '--web-viewer-port', str(self.web)]
        log = open(Path(log_dir) / f'{name}_rerun.log', 'w')
        self.logs.append(log)
        # Own process groups: stopping one stops its children too (rerun_cli runs the viewer
        # binary as a child), and nothing else.
        self.procs.append(subprocess.Popen(rerun + [str(f) for f in files], stdout=log,
                                           stderr=subprocess.STDOUT, start_new_session=True))
        self.profile = tempfile.mkdtemp(prefix='viewer_browser_')
        log = open(Path(log_dir) / f'{name}_chromium.log', 'w')
        self.logs.append(log)
        self.procs.append(subprocess.Popen(
            [chromium, '--headless=new', '--no-sandbox', '--disable-gpu-sandbox',
             '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
             f'--window-size={size[0]},{size[1]}', '--hide-scrollbars', '--no-first-run',
             f'--remote-debugging-port={self.cdp}', '--remote-debugging-address=127.0.0.1',
             f'--user-data-dir={self.profile}', 'about:blank'], stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True))
        wait_port(self.web, 60.0)
        wait_port(self.grpc, 60.0)
        wait_port(self.cdp, 60.0)
        targets = json.loads(urllib.request.urlopen(
            f'http://127.0.0.1:{self.cdp}/json/list', timeout=10).read())
        page = next(t for t in targets if t.get('type') == 'page')
        self.tools = DevTools(page['webSocketDebuggerUrl'])
        self.tools.call('Page.enable')
        self.tools.call('Emulation.setDeviceMetricsOverride', width=size[0], height=size[1],
                        deviceScaleFactor=1, mobile=False)

    def navigate(self, fragment=''):
        """Open the web viewer on the served recording; return the time of the navigation."""
        source = f'rerun+http://127.0.0.1:{self.grpc}/proxy{fragment}'
        # WebGL: SwiftShader has WebGL2, no WebGPU.
        url = (f'http://127.0.0.1:{self.web}/?url={urllib.parse.quote(source, safe="")}'
               '&renderer=webgl')
        t0 = time.monotonic()
        self.tools.call('Page.navigate', url=url)
        return t0

    def screenshot(self):
        """Return the page as PNG bytes."""
        return base64.b64decode(self.tools.call('Page.captureScreenshot', format='png')['data'])

    def state_text(self):
        """Return the printable characters of the web viewer's state (recordings, ids)."""
        expr = ('(async () => { const s = await window._handle.viewer_state();'
                ' return Array.from(s, c => (c >= 32 && c < 127) ? String.fromCharCode(c)'
                " : ' ').join(''); })()")
        try:
            result = self.tools.call('Runtime.evaluate', expression=expr, awaitPromise=True,
                                     returnByValue=True)
        except RuntimeError:
            return ''
        return str(result.get('result', {}).get('value', ''))

    def wait_loaded(self, t0, timeout, application_id='gear_twin', settle=3, period=4.0,
                    unlike=None, tolerance=1e-5):
        """
        Wait until the recording is open and the page stops changing.

        Open: the viewer's state names the recording's application id (before that it shows
        its loading and welcome screens). Still: `settle` screenshots `period` s apart are the
        same below the top bar (which shows the streaming latency), up to a fraction
        `tolerance` of their pixels, and differ from the PNG `unlike` (the page before a change
        was asked for). Returns (seconds from t0 to the first of them, its PNG).
        """
        last, same, first, first_png = None, 0, None, None
        while time.monotonic() - t0 < timeout:
            time.sleep(period)
            try:
                png = self.screenshot()
            except TimeoutError:                     # the page is busy (decoding, compiling)
                continue
            if self.progress is not None:            # what the page shows now (debugging)
                self.progress.write_bytes(png)
            if application_id not in self.state_text():
                continue
            body = _pixels(png)[40:]
            if unlike is not None and body.shape == unlike.shape and np.mean(
                    np.any(body != unlike, axis=-1)) < 1e-3:
                continue
            if last is not None and body.shape == last.shape and np.mean(
                    np.any(body != last, axis=-1)) < tolerance:
                same += 1
                if same >= settle:
                    return first - t0, first_png
            else:
                last, same, first, first_png = body, 1, time.monotonic(), png
        raise TimeoutError(f'the web viewer did not settle within {timeout:.0f} s')

    def close(self):
        try:
            self.tools.close()
        except (AttributeError, OSError):
            pass
        for p in self.procs:
            _signal_group(p, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait(timeout=10)
        for log in self.logs:
            log.close()
        shutil.rmtree(self.profile, ignore_errors=True)


def main(argv=None):
    """Run the browser check; print the screenshots and the final `viewer_browser:` line."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('recording', nargs='?', default=str(ROOT / 'out' / 'demo' / 'twin.rrd'),
                    help='twin recording (.rrd; default out/demo/twin.rrd from make demo)')
    ap.add_argument('--out', default=str(ROOT / 'out' / 'viewer_browser'),
                    help='folder of the screenshots')
    ap.add_argument('--size', default='1920x1080', help='browser window, WxH pixels')
    ap.add_argument('--timeout', type=float, default=600.0,
                    help='seconds to wait for each load (default 600)')
    ap.add_argument('--progress', action='store_true',
                    help='keep the latest screenshot while loading (<name>_loading.png)')
    args = ap.parse_args(argv)
    # SIGTERM (timeout, kill): unwind, so the finally blocks stop the processes started here.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    path = Path(args.recording)
    if not path.is_file():
        sys.exit(f'viewer_browser: {path} not found: run `make demo` first or name a .rrd')
    size = tuple(int(v) for v in args.size.lower().split('x'))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    chromium = find_chromium()
    load = os.getloadavg()
    print(f'viewer_browser: {path} ({path.stat().st_size / 1e6:.1f} MB), chromium {chromium},'
          f' load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}', flush=True)
    shots = []
    session = Session([path], chromium, size, out, 'default', args.progress)
    try:
        t0 = session.navigate()
        loaded_s, png = session.wait_loaded(t0, args.timeout)
        (out / 'default.png').write_bytes(png)
        shots.append(out / 'default.png')
        print(f'default blueprint: loaded in {loaded_s:.1f} s -> {out / "default.png"}',
              flush=True)
        t_peak, k = peak_stamp(path)
        send_blueprint(f'rerun+http://127.0.0.1:{session.grpc}/proxy', path,
                       peak_blueprint(path, t_peak))
        t1 = time.monotonic()
        peak_s, png = session.wait_loaded(t1, args.timeout, unlike=_pixels(png)[40:],
                                          tolerance=2e-3)
        (out / 'peak_3d.png').write_bytes(png)
        shots.append(out / 'peak_3d.png')
        print(f'3D view at the resonance peak (K = {k:.2f}, stamp {t_peak:.3f} s): shown after'
              f' {peak_s:.1f} s -> {out / "peak_3d.png"}', flush=True)
    finally:
        session.close()
    print(f'viewer_browser: loaded_s={loaded_s:.1f} screenshots={len(shots)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
