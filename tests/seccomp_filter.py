"""A seccomp allow list applied to a child process (libseccomp through ctypes): what a
systemd unit's SystemCallFilter= does to its service, without systemd."""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable, Iterable

SCMP_ACT_KILL_PROCESS = 0x80000000
SCMP_ACT_ALLOW = 0x7FFF0000


def scmp_act_errno(errno: int) -> int:
    return 0x00050000 | (errno & 0x0000FFFF)


def available() -> bool:
    return ctypes.util.find_library("seccomp") is not None


def allow_only(names: Iterable[str], default_action: int) -> Callable[[], None]:
    """A ``preexec_fn``: in the child, only ``names`` are allowed; any other call gets
    ``default_action`` (SCMP_ACT_KILL_PROCESS, or scmp_act_errno(EPERM) as
    SystemCallErrorNumber=EPERM). Names this kernel does not know are skipped."""
    wanted = sorted(set(names))

    def apply() -> None:
        lib = ctypes.CDLL(ctypes.util.find_library("seccomp"), use_errno=True)
        lib.seccomp_init.restype = ctypes.c_void_p
        lib.seccomp_init.argtypes = [ctypes.c_uint32]
        lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
        lib.seccomp_rule_add.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                         ctypes.c_uint]  # fmt: skip
        lib.seccomp_load.argtypes = [ctypes.c_void_p]
        ctx = lib.seccomp_init(default_action)
        if not ctx:
            raise OSError("seccomp_init failed")
        for name in wanted:
            nr = lib.seccomp_syscall_resolve_name(name.encode())
            if nr >= 0 and lib.seccomp_rule_add(ctx, SCMP_ACT_ALLOW, nr, 0) != 0:
                raise OSError(f"seccomp_rule_add {name} failed")
        if lib.seccomp_load(ctx) != 0:
            raise OSError("seccomp_load failed")

    return apply
