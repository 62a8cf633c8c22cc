"""One CPU per worker process. No Ray here.

Measured on the 2-core machine (20 NINODE gradient steps through the 5000-step loop): one process takes 15.2 s and
keeps both cores busy, the same 20 steps take 13.3 s pinned to one core, and two processes side by side take 80-84 s
for 22 steps each unpinned (they fight over both cores: slower than running them one after the other, 76 s) but
52 and 63 s pinned one to each core. So a worker that trains next to other workers holds one core of its own.

`claim_core()` picks a CPU of this process's affinity set that no other process on this host holds, holds it by an
exclusive lock on /tmp/ninode-cpu-<i>.lock for the rest of the process's life (the kernel drops the lock when the
process ends, however it ends), and pins every thread of the process to it.
"""
from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_FOLDER = Path('/tmp')
_held: dict = {}        # the lock file this process holds, and its CPU (at most one)


def claim_core(folder: Path = LOCK_FOLDER) -> int | None:
    """The CPU this process is pinned to, claiming a free one on the first call; None (left unpinned) if every CPU
    of the affinity set is held by another process or pinning is not possible. folder: where the lock files are
    (every process of a host must use the same one)."""
    if 'cpu' in _held:
        return _held['cpu']
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    for cpu in cpus:
        handle = open(Path(folder) / f'ninode-cpu-{cpu}.lock', 'a')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        pin_threads(cpu)
        _held.update(handle=handle, cpu=cpu)
        return cpu
    return None


def pin_threads(cpu: int) -> None:
    """Every thread of this process (those that exist now; later ones inherit it) on `cpu`."""
    for task in Path('/proc/self/task').iterdir():
        try:
            os.sched_setaffinity(int(task.name), {cpu})
        except OSError:          # a thread that ended meanwhile
            pass
