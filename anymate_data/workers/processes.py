"""What the supervisor needs to know about a worker's processes, read from Linux's /proc.

A worker runs in a session of its own (`start_new_session=True`, so its session id and process group
id are its pid). Everything it starts stays in that session unless it calls setsid itself, so the
session is the unit we measure (resident memory) and kill.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass

PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")

# A full /proc scan costs ~0.5 ms per 100 processes; re-reading known members costs one small read
# each. New members of a session are looked for this often; known ones are measured at every poll.
SESSION_RESCAN_INTERVAL_S = 0.5


@dataclass(frozen=True)
class ProcessStat:
    pid: int
    state: str
    parent_pid: int
    process_group: int
    session: int
    rss_bytes: int


def read_stat(pid: int) -> ProcessStat | None:
    """The process's /proc/<pid>/stat, or None when it no longer exists."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            raw = handle.read()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    # The command name (field 2) sits in parentheses and may itself hold spaces and parentheses.
    fields = raw[raw.rindex(b")") + 2:].split()
    return ProcessStat(
        pid=pid,
        state=fields[0].decode(),
        parent_pid=int(fields[1]),
        process_group=int(fields[2]),
        session=int(fields[3]),
        rss_bytes=int(fields[21]) * PAGE_SIZE,
    )


def all_pids() -> list[int]:
    return [int(entry.name) for entry in os.scandir("/proc") if entry.name.isdigit()]


def session_members(session_id: int) -> list[int]:
    """Pids of every process (zombies included) whose session is `session_id`."""
    members = []
    for pid in all_pids():
        stat = read_stat(pid)
        if stat is not None and stat.session == session_id:
            members.append(pid)
    return members


def children_of(parent_pid: int) -> list[ProcessStat]:
    """Direct children of `parent_pid`, zombies included (state 'Z')."""
    children = []
    for pid in all_pids():
        stat = read_stat(pid)
        if stat is not None and stat.parent_pid == parent_pid:
            children.append(stat)
    return children


def kill_session(session_id: int) -> None:
    """SIGKILL the process group `session_id` and any member of the session that left the group.

    Call this before reaping the session leader: while the leader is an unreaped child of ours its
    pid cannot be reused, so the group and session ids still name only the worker's processes.
    """
    try:
        os.killpg(session_id, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    for pid in session_members(session_id):
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


class SessionMemory:
    """Resident memory of a session's processes, cheap enough to poll every 50 ms.

    Shared pages (a forked child's) count once per process: the sum over-estimates, which is the
    safe side for a cap.
    """

    def __init__(self, session_id: int, rescan_interval_s: float = SESSION_RESCAN_INTERVAL_S):
        self.session_id = session_id
        self.rescan_interval_s = rescan_interval_s
        self._members: set[int] = {session_id}
        self._next_rescan = 0.0

    def rss_bytes(self) -> int:
        now = time.monotonic()
        if now >= self._next_rescan:
            self._members = set(session_members(self.session_id)) | {self.session_id}
            self._next_rescan = now + self.rescan_interval_s
        total = 0
        for pid in list(self._members):
            stat = read_stat(pid)
            if stat is None or stat.session != self.session_id:
                self._members.discard(pid)
                continue
            total += stat.rss_bytes
        return total
