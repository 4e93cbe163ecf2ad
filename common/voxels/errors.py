"""Errors of the voxel grid package."""

from __future__ import annotations


class VoxelError(ValueError):
    """Bad grid parameters or inputs (the message names the field and the value)."""


class BtFormatError(VoxelError):
    """An OctoMap .bt file that cannot be read (the message names the file and what is wrong)."""
