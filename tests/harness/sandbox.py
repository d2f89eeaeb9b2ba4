"""Run a command under the sandbox of a systemd unit file, without systemd.

Real systemd as PID 1 is not available to the suite, so this builds the parts of the unit's sandbox
that decide whether the daemon and its pipeline child can work, from the unit file itself:

- the system call filter: the `SystemCallFilter=` lines in order (the first line an allow-list, later
  `~` lines take sets away, later plain lines add back), each `@set` expanded by `systemd-analyze
  syscall-filter` (the same tables systemd compiles in), installed with libseccomp (the `pyseccomp`
  binding); a call outside the list fails with `SystemCallErrorNumber=` as systemd makes it fail;
- `NoNewPrivileges=` (prctl PR_SET_NO_NEW_PRIVS, which libseccomp needs anyway);
- `Nice=` and `UMask=`, and, when started as root with `--user`, the unit's user (groups dropped).

Not emulated: the mount namespace (ProtectSystem, PrivateTmp, ...), `PrivateUsers=`, cgroup limits
(`MemoryMax=`), device and address-family policies: none of them touches a system call the daemon
makes on the paths the tests fly.

    python -m harness.sandbox UNIT [--user NAME] [--syscall-filter LINE ...] -- COMMAND ...

`--syscall-filter` replaces the unit's filter lines (a test of what a stricter unit refuses).
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import functools
import os
import pwd
import subprocess
import sys
import threading
from pathlib import Path

from .daemon import Daemon

PR_SET_NO_NEW_PRIVS = 38


def unit_settings(unit: Path, section: str = "Service") -> dict[str, list[str]]:
    """Every `Key=value` of `section`, values in file order (systemd's unit files repeat keys)."""
    settings: dict[str, list[str]] = {}
    current = None
    for raw in unit.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = line[1:-1]
        elif current == section and "=" in line:
            key, value = line.split("=", 1)
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


@functools.lru_cache(maxsize=1)
def syscall_sets() -> dict[str, list[str]]:
    """systemd's named sets, as `systemd-analyze syscall-filter` prints them: name → members."""
    out = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True, text=True, check=True,
                         timeout=60).stdout
    sets: dict[str, list[str]] = {}
    name = None
    for line in out.splitlines():
        if line.startswith("@"):
            name = line.strip()
            sets[name] = []
        elif name and line.strip() and not line.strip().startswith("#"):
            sets[name].append(line.strip())
    return sets


def expand(names: list[str], seen: frozenset[str] = frozenset()) -> set[str]:
    """System call names, with every `@set` replaced by its members (nested sets included)."""
    out: set[str] = set()
    for n in names:
        if not n.startswith("@"):
            out.add(n)
        elif n not in seen:
            if n not in syscall_sets():
                raise ValueError(f"unknown system call set {n} (not in systemd-analyze syscall-filter)")
            out |= expand(syscall_sets()[n], seen | {n})
    return out


def allowed_syscalls(filter_lines: list[str]) -> set[str]:
    """The allow-list that systemd builds from `SystemCallFilter=` lines (allow-list mode only)."""
    if not filter_lines or filter_lines[0].startswith("~"):
        raise ValueError("only an allow-list filter (a first SystemCallFilter= line without ~) is emulated")
    allowed: set[str] = set()
    for line in filter_lines:
        deny = line.startswith("~")
        names = expand(line.lstrip("~").split())
        allowed = allowed - names if deny else allowed | names
    return allowed


def error_number(settings: dict[str, list[str]]) -> int:
    """`SystemCallErrorNumber=` as an errno value; systemd kills the process when it is not set."""
    name = (settings.get("SystemCallErrorNumber") or [""])[-1]
    if not name:
        raise ValueError("the unit sets no SystemCallErrorNumber=: a refused call would kill, not fail")
    return getattr(errno, name)


def build_filter(allowed: set[str], err: int):
    """The libseccomp filter: `allowed` pass, every other call fails with `err`; (filter, rules)."""
    import pyseccomp as seccomp

    f = seccomp.SyscallFilter(defaction=seccomp.ERRNO(err))
    n = 0
    for name in sorted(allowed):
        try:
            f.add_rule(seccomp.ALLOW, name)
            n += 1
        except (OSError, ValueError, RuntimeError):
            pass  # not a call of this architecture or this libseccomp (systemd skips those too)
    return f, n


def drop_to_user(user: str) -> None:
    """Become `user` (its own group, no supplementary groups), as systemd's `User=` does."""
    pw = pwd.getpwnam(user)
    os.setgroups([])
    os.setgid(pw.pw_gid)
    os.setuid(pw.pw_uid)


def enter(settings: dict[str, list[str]], filter_lines: list[str], user: str | None) -> int:
    """Apply the unit's sandbox to this process, in systemd's order: nice, user, umask, NNP, filter
    (built first, while this process can still read everything); how many calls the filter allows."""
    f, n = build_filter(allowed_syscalls(filter_lines), error_number(settings))
    if settings.get("Nice") and os.geteuid() == 0:  # a negative nice needs root, as systemd has it
        os.setpriority(os.PRIO_PROCESS, 0, int(settings["Nice"][-1]))
    if user:
        drop_to_user(user)
    if settings.get("UMask"):
        os.umask(int(settings["UMask"][-1], 8))
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS) failed")
    f.load()
    return n


class SandboxedDaemon(Daemon):
    """`slopemap run --config CONFIG` under `unit`'s sandbox, started through this module's command
    line; otherwise a `Daemon` (the same log collection, waits and clean-up after a failed test)."""

    def __init__(self, unit: Path, config: Path, *, user: str | None = None, env: dict | None = None):
        self.lines: list[str] = []
        cmd = [sys.executable, "-m", "harness.sandbox", str(unit), *(["--user", user] if user else []), "--",
               sys.executable, "-m", "slopemap.daemon.cli", "run", "--config", str(config)]
        tests_dir = str(Path(__file__).resolve().parents[1])
        path = os.pathsep.join(filter(None, [tests_dir, os.environ.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONPATH": path, **(env or {})})
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()
        Daemon.started.append(self)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m harness.sandbox", description=__doc__.splitlines()[0])
    p.add_argument("unit", type=Path)
    p.add_argument("--user", help="run as this user (the caller must be root)")
    p.add_argument("--syscall-filter", action="append", help="a SystemCallFilter= value, replacing the unit's")
    p.add_argument("command", nargs="+")
    args = p.parse_args(argv)
    settings = unit_settings(args.unit)
    lines = args.syscall_filter or settings.get("SystemCallFilter", [])
    n = enter(settings, lines, args.user)
    print(f"sandbox: {args.unit.name}: {n} system calls allowed, the rest fail with "
          f"{settings['SystemCallErrorNumber'][-1]}; user {pwd.getpwuid(os.getuid()).pw_name}", file=sys.stderr,
          flush=True)
    os.execvp(args.command[0], args.command)


if __name__ == "__main__":
    main()
