"""What the project's cffi bindings share (the firmware's host fleet, the bridge's codec):
a C header's declarations for ``ffi.cdef`` and a library opened on first use."""
from __future__ import annotations

from pathlib import Path

from cffi import FFI


def declarations(header: Path) -> str:
    """The header's text without preprocessor lines, as cffi's cdef wants it."""
    return "\n".join(l for l in header.read_text().splitlines() if not l.lstrip().startswith("#"))


class LazyLibrary:
    """``ffi.dlopen(path)`` on the first ``get()``; a missing file raises ``missing(message)``
    with ``hint`` (how to build it), so importing a binding never needs the library."""

    def __init__(self, ffi: FFI, path: Path, missing: type[Exception], hint: str):
        self.ffi, self.path, self.missing, self.hint = ffi, path, missing, hint
        self._lib = None

    def get(self):
        if self._lib is None:
            if not self.path.exists():
                raise self.missing(f"{self.path} not found: {self.hint}")
            self._lib = self.ffi.dlopen(str(self.path))
        return self._lib
