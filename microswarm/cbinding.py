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


BUILD_HINT = "run `make codec` (or `make setup`)"   # how the bridge's and mocap's libraries are built


def compiled_library(headers, path: Path, missing: type[Exception], hint: str = BUILD_HINT) -> tuple[FFI, "LazyLibrary"]:
    """A binding's ``(ffi, library)``: an FFI given every header's declarations, and its library
    at ``path`` opened on first use (:class:`LazyLibrary`)."""
    ffi = FFI()
    for header in headers:
        ffi.cdef(declarations(header))
    return ffi, LazyLibrary(ffi, path, missing, hint)


class KeptViews:
    """C views (``ffi.from_buffer(ctype, a)``) of the arrays a binding is given call after call (a
    group node passes the same state arrays, its two reference tables, the controller's outputs
    every tick): made once per array object and kept, a few at a time.  A view is of the array's
    memory, read by C at each call, so keeping it is safe as long as the array lives: the entry
    holds the array, whose id therefore cannot be reused meanwhile."""

    def __init__(self, ffi: FFI, ctype, keep: int = 8):
        self._ffi, self._ctype, self._keep = ffi, ctype, keep
        self._views: dict = {}            # id -> (array, its view)

    def __call__(self, a):
        kept = self._views.get(id(a))
        if kept is not None and kept[0] is a:
            return kept[1]
        if len(self._views) >= self._keep:
            self._views.clear()
        view = self._ffi.from_buffer(self._ctype, a)
        self._views[id(a)] = (a, view)
        return view
