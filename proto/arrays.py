"""Arrays on the wire: dtype + shape + raw little-endian bytes, checked on the way in."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

DType = Literal["float64", "float32", "int64", "int32", "uint8", "bool"]
MAX_NDIM = 6


class WireArray(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    dtype: DType
    shape: list[int] = Field(max_length=MAX_NDIM)
    data: bytes

    @model_validator(mode="after")
    def _size_matches(self) -> WireArray:
        if any(d < 0 for d in self.shape):
            raise ValueError(f"negative dimension in shape {self.shape}")
        expected = math.prod(self.shape) * np.dtype(self.dtype).itemsize
        if len(self.data) != expected:
            raise ValueError(
                f"{len(self.data)} bytes for a {self.dtype} array of shape {self.shape} "
                f"(expected {expected})"
            )
        return self

    @classmethod
    def of(cls, array: np.ndarray) -> WireArray:
        a = np.asarray(array)
        name = "bool" if a.dtype == np.bool_ else a.dtype.name
        if name not in DType.__args__:  # type: ignore[attr-defined]
            raise ValueError(f"dtype {a.dtype} cannot go on the wire")
        little = a.astype(a.dtype.newbyteorder("<"), copy=False)
        return cls(dtype=name, shape=list(a.shape), data=np.ascontiguousarray(little).tobytes())

    def numpy(
        self,
        shape: tuple[int | None, ...] | None = None,
        dtype: str | tuple[str, ...] | None = None,
        finite: bool = True,
    ) -> np.ndarray:
        """The array, after checking shape (None: any size), dtype and finiteness."""
        if dtype is not None:
            allowed = (dtype,) if isinstance(dtype, str) else dtype
            if self.dtype not in allowed:
                raise ValueError(f"dtype {self.dtype}, expected one of {allowed}")
        if shape is not None and (
            len(shape) != len(self.shape)
            or any(
                want is not None and want != got
                for want, got in zip(shape, self.shape, strict=True)
            )
        ):
            raise ValueError(f"shape {tuple(self.shape)}, expected {shape}")
        a = np.frombuffer(self.data, dtype=np.dtype(self.dtype).newbyteorder("<"))
        a = a.reshape(self.shape).astype(np.dtype(self.dtype), copy=True)
        if finite and a.dtype.kind == "f" and not np.isfinite(a).all():
            raise ValueError("array has non-finite values")
        return a


def pack_arrays(arrays: dict[str, np.ndarray]) -> dict[str, WireArray]:
    return {name: WireArray.of(a) for name, a in arrays.items()}


def unpack_arrays(arrays: dict[str, WireArray]) -> dict[str, np.ndarray]:
    return {name: a.numpy() for name, a in arrays.items()}
