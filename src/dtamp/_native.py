"""Native CPU kernels: Numba loops called from XLA programs through XLA's typed FFI.

XLA runs dtamp's small kernels at about a microsecond per operation
(docs/method.md, "Where a steady solve's time goes"), so a computation of many
small steps, such as the collision distances at every sample time, runs
several times faster as one compiled loop. A handler here is a Numba
``@cfunc`` with the C signature of an XLA FFI handler
(``XLA_FFI_Error* (XLA_FFI_CallFrame*)``, ``xla/ffi/api/c_api.h``), reading
the call frame's plain C structs from raw memory; registered as a custom-call
target, it runs inside the jitted kernels, in XLA's own runtime (no Python
callback: about 5 us per call).

Only the CPU backend has these targets. :func:`dtamp._config.native_kernels`
says whether they are used; where they are not (another backend, Numba
missing, ``DTAMP_NATIVE=off``), callers run their JAX code, which stays the
reference the native kernels are tested against. This module imports Numba:
import it only when native kernels are used.

The handlers report no errors (they return a null ``XLA_FFI_Error*``): their
inputs are arrays whose shapes the tracing side fixed, and they do no I/O.
"""

from __future__ import annotations

import ctypes
from typing import Any

import jax
from numba import njit, types
from numba.extending import intrinsic
from numba.np.numpy_support import carray as _carray

__all__ = [
    "aliased_vector",
    "data_address",
    "float64_matrix",
    "float64_vector",
    "int32_matrix",
    "int32_vector",
    "not_executing",
    "register",
    "word",
]

#: The XLA FFI API version the handlers report (``XLA_FFI_API_MAJOR`` and
#: ``XLA_FFI_API_MINOR`` of the headers whose layout they read).
API_VERSION = (0, 3)


def register(name: str, handler) -> None:
    """Register a Numba ``@cfunc`` handler as XLA CPU target ``name``.

    The handler is ``int64(int64)``: the call frame's address in, a null error pointer out.
    """
    capsule_new = ctypes.pythonapi.PyCapsule_New
    capsule_new.restype = ctypes.py_object
    capsule_new.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]
    jax.ffi.register_ffi_target(name, capsule_new(handler.address, None, None), platform="cpu")


def _pointer_cast(element):
    @intrinsic
    def cast(typingctx, address):
        signature = types.CPointer(element)(types.int64)

        def codegen(context, builder, sig, args):
            return builder.inttoptr(args[0], context.get_value_type(types.CPointer(element)))

        return signature, codegen

    return cast


# Typed as Any: an intrinsic's Python signature has the typing context first, and
# carray's stubs know nothing of Numba's integers.
carray: Any = _carray
_int64_at: Any = _pointer_cast(types.int64)
_int32_at: Any = _pointer_cast(types.int32)
_float64_at: Any = _pointer_cast(types.float64)


@njit(cache=True)
def word(address, k):
    """The k-th 8-byte word at ``address`` (a pointer, a size_t or an int64 field)."""
    return carray(_int64_at(address), (k + 1,))[k]


@njit(cache=True)
def not_executing(frame):
    """Answer XLA's metadata query; True unless the frame asks to execute.

    ``XLA_FFI_CallFrame`` is struct_size, extension_start, api, ctx, stage
    (int32 at byte 32), args, rets, attrs, future. An extension
    (``XLA_FFI_Extension_Base``: struct_size, type as int32 at byte 8, next)
    of type 1 is the metadata query, whose ``XLA_FFI_Metadata*`` follows
    the base; there the api_version struct (struct_size, extension_start,
    major, minor) starts at byte 8 and the traits (uint32) are at byte 32.
    """
    extension = word(frame, 1)
    if extension != 0 and carray(_int32_at(extension + 8), (1,))[0] == 1:
        metadata = word(extension, 3)
        version = carray(_int32_at(metadata + 24), (2,))
        version[0] = API_VERSION[0]
        version[1] = API_VERSION[1]
        carray(_int32_at(metadata + 32), (1,))[0] = 0
        return True
    return carray(_int32_at(frame + 32), (1,))[0] != 3  # XLA_FFI_ExecutionStage_EXECUTE


@njit(cache=True)
def _buffer(frame, offset, k):
    # XLA_FFI_Args at byte 40 and XLA_FFI_Rets at byte 80 of the frame: struct_size,
    # extension_start, size, types, then the array of buffer pointers.
    return word(word(frame + offset, 4), k)


@njit(cache=True)
def _dim(buffer, k):
    # XLA_FFI_Buffer: struct_size, extension_start, dtype, data, rank, dims.
    return word(word(buffer, 5), k)


@njit(cache=True)
def data_address(frame, k, result):
    """The data pointer of argument (or result) ``k``: an aliased argument and result share it."""
    return word(_buffer(frame, 80 if result else 40, k), 3)


@njit(cache=True)
def aliased_vector(frame, argument, result):
    """Result ``result`` as a 1-d float64 array that starts as argument ``argument``.

    The two are aliased (``input_output_aliases``), so XLA passes one buffer
    through and nothing is copied; where it could not alias them, the
    argument is copied over first.
    """
    out = float64_vector(frame, result, True)
    if data_address(frame, argument, False) != data_address(frame, result, True):
        out[:] = float64_vector(frame, argument, False)
    return out


@njit(cache=True)
def float64_matrix(frame, k, result):
    """Argument (or result) ``k`` of the frame as a 2-d float64 array (row-major, XLA's default)."""
    buffer = _buffer(frame, 80 if result else 40, k)
    return carray(_float64_at(word(buffer, 3)), (_dim(buffer, 0), _dim(buffer, 1)))


@njit(cache=True)
def float64_vector(frame, k, result):
    """Argument (or result) ``k`` of the frame as a 1-d float64 array."""
    buffer = _buffer(frame, 80 if result else 40, k)
    return carray(_float64_at(word(buffer, 3)), (_dim(buffer, 0),))


@njit(cache=True)
def int32_matrix(frame, k):
    """Argument ``k`` of the frame as a 2-d int32 array."""
    buffer = _buffer(frame, 40, k)
    return carray(_int32_at(word(buffer, 3)), (_dim(buffer, 0), _dim(buffer, 1)))


@njit(cache=True)
def int32_vector(frame, k):
    """Argument ``k`` of the frame as a 1-d int32 array."""
    buffer = _buffer(frame, 40, k)
    return carray(_int32_at(word(buffer, 3)), (_dim(buffer, 0),))
