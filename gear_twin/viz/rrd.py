"""Rerun recording files and viewer addresses: `rerun rrd optimize`, gRPC URLs, a TCP probe."""

from pathlib import Path
import socket
from urllib.parse import urlsplit

DEFAULT_PORT = 9876


def compact_rrd(path, timeout=600.0):
    """
    Rewrite an .rrd file with `rerun rrd optimize` (chunks compacted); return None or the reason.

    The optimized copy replaces the file only when the tool succeeded; otherwise the file is
    left as it was and the reason (exit code and the tool's last line) is returned.
    """
    import os
    import subprocess
    import sys
    path = Path(path)
    tmp = path.with_name(path.name + '.optimize.rrd')
    cmd = [sys.executable, '-m', 'rerun_cli', 'rrd', 'optimize', str(path), '-o', str(tmp)]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as exc:
        tmp.unlink(missing_ok=True)
        return f'rerun rrd optimize {path}: {exc}; the recording is left uncompacted'
    if done.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
        tmp.unlink(missing_ok=True)
        last = (done.stderr.strip().splitlines() or ['no output'])[-1]
        return (f'rerun rrd optimize {path} failed (exit {done.returncode}: {last}); the'
                ' recording is left uncompacted')
    os.replace(tmp, path)
    return None


def grpc_url(address):
    """
    Return the rerun gRPC URL for a viewer address.

    Accepts a full URL (`rerun+http://host:port/proxy`), `host:port`, `host` or a bare port.
    """
    address = str(address).strip()
    if not address:
        raise ValueError('rerun viewer address is empty')
    if '://' in address:
        return address
    if address.isdigit():
        return f'rerun+http://127.0.0.1:{address}/proxy'
    if ':' not in address:
        address = f'{address}:{DEFAULT_PORT}'
    return f'rerun+http://{address}/proxy'


def probe_viewer(url, timeout=1.0):
    """
    Check that something listens at the viewer URL's host and port.

    Returns None when a TCP connection succeeds within `timeout` (s), otherwise the reason. The
    rerun gRPC client would otherwise retry in the background and block the final flush.
    """
    parts = urlsplit(url)
    host = parts.hostname or '127.0.0.1'
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError as exc:
        return f'bad address {url!r}: {exc}'
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return f'no rerun viewer at {url} ({exc})'
