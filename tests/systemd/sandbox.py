"""Run a command under the kernel mechanisms behind the unit's sandboxing settings, without a
running systemd: what ``systemd/companion.service`` asks systemd to do, done here directly, so the
daemon can be tried under each setting on a machine where no systemd manager runs (CI, a
container). Standard library only (libseccomp through ctypes); run as root, it drops everything
before it executes the command::

    python tests/systemd/sandbox.py [--protect-system-strict --writable DIR ...] [--protect-home]
        [--private-tmp] [--user NAME] [--no-new-privileges] [--empty-capabilities]
        [--system-call-filter] [--restrict-address-families] [--memory-deny-write-execute]
        -- COMMAND ...

Mapping (systemd setting -> mechanism used here):

- ``ProtectSystem=strict`` + ``StateDirectory=``/``CacheDirectory=``: a private mount namespace in
  which every mount but /proc, /sys and /dev is remounted read-only, and the writable directories
  are bind mounts of their own left writable;
- ``ProtectHome=yes``: /home, /root and /run/user hidden under empty, inaccessible tmpfs (``--keep
  DIR`` binds one directory back, read-only, for an interpreter that is installed under a home);
- ``PrivateTmp=yes``: fresh tmpfs on /tmp and /var/tmp;
- ``ProtectProc=invisible`` (and ``ProcSubset=pid``): a procfs of its own on /proc mounted with
  ``hidepid=invisible`` (and ``subset=pid``);
- ``User=``/``Group=``/``SupplementaryGroups=``: setgroups/setgid/setuid to that user;
- ``NoNewPrivileges=yes``: ``prctl(PR_SET_NO_NEW_PRIVS)``;
- ``CapabilityBoundingSet=`` (empty): ``prctl(PR_CAPBSET_DROP)`` of every capability;
- ``SystemCallFilter=@system-service`` + ``~@privileged @resources`` with
  ``SystemCallErrorNumber=EPERM`` and ``SystemCallArchitectures=native``: a seccomp allow list of
  exactly those system calls (the groups as this machine's ``systemd-analyze syscall-filter``
  lists them), EPERM for the rest;
- ``RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6``: ``socket()`` allowed for those families
  only (EAFNOSUPPORT otherwise), as systemd's filter does;
- ``MemoryDenyWriteExecute=yes``: ``prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN)``, the kernel's
  own form of the setting (no writable-and-executable mapping, no mapping made executable later).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import grp
import os
import pwd
import socket
import subprocess
import sys
from pathlib import Path

CLONE_NEWNS = 0x00020000
MS_RDONLY, MS_NOSUID, MS_NODEV, MS_REMOUNT, MS_BIND, MS_REC, MS_PRIVATE = 1, 2, 4, 32, 4096, 16384, 1 << 18
PR_CAPBSET_DROP, PR_SET_NO_NEW_PRIVS, PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 24, 38, 65, 1
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4
KEEP_WRITABLE_PREFIXES = ("/proc", "/sys", "/dev")

libc = ctypes.CDLL(None, use_errno=True)


def _check(rc: int, what: str) -> None:
    if rc != 0:
        e = ctypes.get_errno()
        raise OSError(e, f"{what}: {os.strerror(e)}")


def _mount(src: str | None, target: str, fstype: str | None, flags: int, data: str | None = None) -> None:
    _check(libc.mount(src and src.encode(), target.encode(), fstype and fstype.encode(), ctypes.c_ulong(flags),
                      data and data.encode()), f"mount {target}")


def _mount_points() -> list[str]:
    with open("/proc/self/mountinfo") as f:
        return [line.split()[4].replace("\\040", " ") for line in f]


def protect_system_strict(writable: list[str], owner: pwd.struct_passwd | None) -> None:
    for d in writable:
        os.makedirs(d, exist_ok=True)
        if owner is not None:  # as systemd creates StateDirectory=/CacheDirectory= for User=
            os.chown(d, owner.pw_uid, owner.pw_gid)
        _mount(d, d, None, MS_BIND)
    keep = {os.path.realpath(d) for d in writable}
    for mp in _mount_points():
        if mp in keep or any(mp == p or mp.startswith(p + "/") for p in KEEP_WRITABLE_PREFIXES):
            continue
        try:
            _mount(None, mp, None, MS_REMOUNT | MS_BIND | MS_RDONLY)
        except OSError as e:
            if e.errno not in (errno.ENOENT, errno.EACCES):  # a mount shadowed by another
                raise


def hide(paths: list[str], mode: str) -> None:
    for p in paths:
        if os.path.isdir(p):
            _mount("tmpfs", p, "tmpfs", MS_NOSUID | MS_NODEV, f"mode={mode}")


def syscall_group(name: str, seen: set[str] | None = None) -> set[str]:
    """The system calls of a ``@group`` as this machine's systemd-analyze lists them, nested groups expanded."""
    seen = set() if seen is None else seen
    if name in seen:
        return set()
    seen.add(name)
    out = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True, text=True, check=True).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        calls |= syscall_group(item, seen) if item.startswith("@") else {item}
    return calls


class _ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64), ("datum_b", ctypes.c_uint64)]


def load_seccomp(system_call_filter: bool, address_families: bool) -> None:
    lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                           ctypes.POINTER(_ArgCmp)]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    deny = 0x00050000 | errno.EPERM  # SCMP_ACT_ERRNO(EPERM)
    if system_call_filter:
        allowed = syscall_group("@system-service") - syscall_group("@privileged") - syscall_group("@resources")
        ctx = lib.seccomp_init(ctypes.c_uint32(deny))
    else:
        allowed = set()
        ctx = lib.seccomp_init(ctypes.c_uint32(SCMP_ACT_ALLOW))
    if not ctx:
        raise OSError("seccomp_init failed")
    socket_nr = lib.seccomp_syscall_resolve_name(b"socket")
    for name in sorted(allowed):
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0 or (address_families and nr == socket_nr):
            continue  # not a system call of this architecture
        _check(lib.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, nr, 0, None), f"seccomp allow {name}")
    if address_families:
        families = (socket.AF_UNIX, socket.AF_INET, socket.AF_INET6)
        if system_call_filter:
            for fam in families:
                cmp = (_ArgCmp * 1)(_ArgCmp(0, SCMP_CMP_EQ, fam, 0))
                _check(lib.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, socket_nr, 1, cmp), "seccomp socket family")
            # the allow list's default is EPERM; systemd answers other families with EAFNOSUPPORT
        else:
            for fam in range(0, 46):
                if fam not in families:
                    cmp = (_ArgCmp * 1)(_ArgCmp(0, SCMP_CMP_EQ, fam, 0))
                    _check(lib.seccomp_rule_add_array(ctx, 0x00050000 | errno.EAFNOSUPPORT, socket_nr, 1, cmp),
                           "seccomp socket family")
    _check(lib.seccomp_load(ctypes.c_void_p(ctx)), "seccomp_load")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="sandbox.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--protect-system-strict", action="store_true")
    ap.add_argument("--writable", action="append", default=[], metavar="DIR")
    ap.add_argument("--protect-home", action="store_true")
    ap.add_argument("--keep", action="append", default=[], metavar="DIR",
                    help="with --protect-home: a directory under a home to bind back read-only (an interpreter installed there)")
    ap.add_argument("--private-tmp", action="store_true")
    ap.add_argument("--protect-proc-invisible", action="store_true")
    ap.add_argument("--proc-subset-pid", action="store_true")
    ap.add_argument("--user", default=None)
    ap.add_argument("--groups", default="", help="supplementary groups, comma separated")
    ap.add_argument("--no-new-privileges", action="store_true")
    ap.add_argument("--empty-capabilities", action="store_true")
    ap.add_argument("--system-call-filter", action="store_true")
    ap.add_argument("--restrict-address-families", action="store_true")
    ap.add_argument("--memory-deny-write-execute", action="store_true")
    ap.add_argument("command", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("no command given")
    if os.geteuid() != 0:
        print("sandbox.py: must run as root (it drops every privilege before the command)", file=sys.stderr)
        return 2
    if a.protect_system_strict or a.protect_home or a.private_tmp or a.protect_proc_invisible or a.proc_subset_pid:
        _check(libc.unshare(CLONE_NEWNS), "unshare(CLONE_NEWNS)")
        _mount(None, "/", None, MS_REC | MS_PRIVATE)
        if a.protect_proc_invisible or a.proc_subset_pid:
            opts = ",".join(o for o, on in (("hidepid=invisible", a.protect_proc_invisible),
                                            ("subset=pid", a.proc_subset_pid)) if on)
            _mount("proc", "/proc", "proc", MS_NOSUID | MS_NODEV, opts)
        if a.private_tmp:
            hide(["/tmp", "/var/tmp"], "1777")
        if a.protect_system_strict:
            protect_system_strict(a.writable, pwd.getpwnam(a.user) if a.user else None)
        if a.protect_home:
            keep = [(d, os.open(d, os.O_RDONLY | os.O_DIRECTORY)) for d in a.keep]
            hide(["/home", "/root", "/run/user"], "0711" if keep else "000")
            for d, fd in keep:  # bound back from the directory opened before the home was hidden
                os.makedirs(d, exist_ok=True)
                _mount(f"/proc/self/fd/{fd}", d, None, MS_BIND | MS_REC)
                _mount(None, d, None, MS_REMOUNT | MS_BIND | MS_RDONLY)
                os.close(fd)
    if a.empty_capabilities:
        for cap in range(0, 64):
            if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0 and ctypes.get_errno() == errno.EINVAL:
                break
    if a.user:
        pw = pwd.getpwnam(a.user)
        gids = [grp.getgrnam(g).gr_gid for g in a.groups.split(",") if g]
        os.setgroups(gids)
        os.setgid(pw.pw_gid)
        os.setuid(pw.pw_uid)
        os.environ["HOME"] = pw.pw_dir
    if a.no_new_privileges or a.system_call_filter or a.restrict_address_families:
        _check(libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0), "PR_SET_NO_NEW_PRIVS")
    if a.memory_deny_write_execute:
        _check(libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0), "PR_SET_MDWE")
    if a.system_call_filter or a.restrict_address_families:
        load_seccomp(a.system_call_filter, a.restrict_address_families)
    os.execvp(cmd[0], cmd)
    return 127


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


def unit_settings(unit: Path) -> dict[str, list[str]]:
    """The ``[Service]`` settings of a unit file: name -> every value in order."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in unit.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]" and "=" in line:
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def unit_args(unit: Path, state_dir: Path, cache_dir: Path, user: str, keep: list[str] = ()) -> tuple[list[str], dict[str, str]]:
    """This launcher's options for the sandboxing settings a unit sets (state and cache directories
    moved to the given ones), and the environment it sets with its paths moved likewise. Raises
    ValueError on a setting of the list above whose value this launcher cannot reproduce."""
    s = unit_settings(unit)
    args: list[str] = ["--user", user]
    groups = " ".join(s.get("SupplementaryGroups", [])).split()
    if groups:
        args += ["--groups", ",".join(groups)]

    def on(name: str, expect: str = "yes") -> bool:
        vals = s.get(name, [])
        if vals and vals[-1] not in (expect, "no", "false"):
            raise ValueError(f"{name}={vals[-1]} is not reproduced by this launcher (only {expect} or no)")
        return bool(vals) and vals[-1] == expect

    if on("ProtectSystem", "strict"):
        args += ["--protect-system-strict", "--writable", str(state_dir), "--writable", str(cache_dir)]
    if on("ProtectHome"):
        args += ["--protect-home"] + [f"--keep={k}" for k in keep]
    if on("PrivateTmp"):
        args.append("--private-tmp")
    if on("ProtectProc", "invisible"):
        args.append("--protect-proc-invisible")
    if on("ProcSubset", "pid"):
        args.append("--proc-subset-pid")
    if on("NoNewPrivileges"):
        args.append("--no-new-privileges")
    if s.get("CapabilityBoundingSet") == [""]:
        args.append("--empty-capabilities")
    if on("MemoryDenyWriteExecute"):
        args.append("--memory-deny-write-execute")
    filters = s.get("SystemCallFilter", [])
    if filters:
        if filters != ["@system-service", "~@privileged @resources"]:
            raise ValueError(f"SystemCallFilter={filters} is not the filter this launcher reproduces")
        if s.get("SystemCallErrorNumber") != ["EPERM"]:
            raise ValueError("SystemCallFilter= without SystemCallErrorNumber=EPERM is not reproduced")
        args.append("--system-call-filter")
    families = s.get("RestrictAddressFamilies", [])
    if families:
        if sorted(" ".join(families).split()) != ["AF_INET", "AF_INET6", "AF_UNIX"]:
            raise ValueError(f"RestrictAddressFamilies={families} is not reproduced by this launcher")
        args.append("--restrict-address-families")
    env: dict[str, str] = {}
    for e in s.get("Environment", []):
        k, _, v = e.partition("=")
        env[k] = v.replace("/var/lib/companion", str(state_dir)).replace("/var/cache/companion", str(cache_dir))
    return args, env
