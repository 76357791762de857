"""The one set of sticky error bits, shared by the particle state and the contact lists.

Errors found under ``jit`` cannot raise; they set bits that stay set (sticky), and the host
runner checks them between chunks (jax-md's ``partition`` does the same for its lists).
Every bit has a class:

* **fatal** — the run is wrong and must stop (a non-finite value, an escaped particle,
  invalid list input, slots exhausted where the capacity is fixed);
* **retryable** — a static capacity was too small: the runner grows it and re-runs the
  chunk from its start, so nothing is dropped silently;
* **warning** — worth knowing, changes nothing (a particle outside the cell grid's box
  is clamped into it and still found).

The state's ``errors`` and the neighbour list's ``error`` hold these same bits.
"""
from __future__ import annotations

import enum

__all__ = ["ErrorCode", "FATAL", "NONFINITE", "RETRYABLE", "WARNING", "LIST_OVERFLOW", "describe_errors", "error_names"]


class ErrorCode(enum.IntFlag):
    """Sticky error bits (state and lists)."""

    NAN = 1                    # a non-finite position, velocity or angular velocity appeared
    SLOT_OVERFLOW = 2          # breakage needed more free slots than the capacity has
    MESH_OVERFLOW = 4          # more candidate triangles near a particle than the mesh stage evaluates
    ESCAPED = 8                # a particle left the scene's domain box
    WALL_OVERFLOW = 16         # more particle-plane entries in reach than the per-step wall capacity
    NEIGHBOR_OVERFLOW = 32     # neighbour-list width K exceeded
    CELL_OVERFLOW = 64         # cell stencil capacity exceeded
    RADIUS_OVERFLOW = 128      # a radius too large for the grid's cell size
    INVALID_INPUT = 256        # non-finite position or invalid radius of an alive particle (list build)
    OUTSIDE_GRID = 512         # a particle outside the grid box (clamped; warning)
    CONTACT_OVERFLOW = 1024    # active-pair capacity exceeded (pairs whose bounding spheres overlap)
    WALL_LIST_OVERFLOW = 2048  # wall-list capacity exceeded (particle-plane entries within reach)
    PAIR_BUCKET_OVERFLOW = 4096  # more active pairs of one shape-size class than its capacity
    RECORD_OVERFLOW = 8192     # a recorded particle had more pair contacts than contact_record's max_pairs
    SAT_OVERFLOW = 16384       # more pairs of one size class left by the facing faces than its full-SAT capacity
    CANDIDATE_OVERFLOW = 32768  # more real pairs in the neighbour list than its compacted candidate list holds
    MESH_LIST_OVERFLOW = 65536  # mesh-list capacity exceeded (particles within reach of a mesh patch)
    RIM_OVERFLOW = 131072      # more polyhedra across a free rim of a rectangle than the rim fallback evaluates
    MESH_SAT_OVERFLOW = 262144  # more polyhedron-triangle pairs at patch boundaries than the mesh SAT list holds
    HALO_OVERFLOW = 524288     # domain decomposition: a particle moved farther than the halo margin in a chunk


_TEXT = {
    ErrorCode.NAN: "a non-finite value appeared in the particle state (time step too large?)",
    ErrorCode.SLOT_OVERFLOW: "breakage produced more fragments than free slots (raise the capacity)",
    ErrorCode.MESH_OVERFLOW: "more candidate mesh triangles near a particle than the mesh stage evaluates",
    ErrorCode.ESCAPED: "a particle left the domain box",
    ErrorCode.WALL_OVERFLOW: "more particle-plane entries in reach than the wall-contact capacity",
    ErrorCode.NEIGHBOR_OVERFLOW: "neighbour capacity K exceeded",
    ErrorCode.CELL_OVERFLOW: "cell stencil capacity exceeded (too many particles around one)",
    ErrorCode.RADIUS_OVERFLOW: "radius too large for the grid cell size",
    ErrorCode.INVALID_INPUT: "non-finite position or invalid radius of an alive particle",
    ErrorCode.OUTSIDE_GRID: "particle outside the grid box (clamped, warning only)",
    ErrorCode.CONTACT_OVERFLOW: "active-pair capacity exceeded (pairs whose bounding spheres overlap)",
    ErrorCode.WALL_LIST_OVERFLOW: "wall-list capacity exceeded (particle-plane entries within reach)",
    ErrorCode.PAIR_BUCKET_OVERFLOW: "more active pairs of one shape-size class than its pair capacity",
    ErrorCode.SAT_OVERFLOW: "more pairs of one shape-size class left by the facing-face test than its "
                            "full-SAT capacity",
    ErrorCode.CANDIDATE_OVERFLOW: "candidate-list capacity exceeded (pairs of the neighbour list)",
    ErrorCode.MESH_LIST_OVERFLOW: "mesh-list capacity exceeded (particles within reach of a mesh patch)",
    ErrorCode.RIM_OVERFLOW: "more polyhedra across a free rim of a rectangle than the rim fallback evaluates",
    ErrorCode.MESH_SAT_OVERFLOW: "more polyhedron-triangle pairs at mesh patch boundaries than the mesh SAT list "
                                 "holds",
    ErrorCode.RECORD_OVERFLOW: "a recorded particle had more pair contacts than contact_record's max_pairs "
                               "(raise max_pairs)",
    ErrorCode.HALO_OVERFLOW: "a particle moved farther than the halo margin within a chunk (domain "
                             "decomposition: re-run with a wider halo)",
}

#: Bits after which the run cannot continue (the runner raises).
FATAL = (ErrorCode.NAN | ErrorCode.ESCAPED | ErrorCode.INVALID_INPUT | ErrorCode.MESH_OVERFLOW
         | ErrorCode.RECORD_OVERFLOW)
#: Fatal bits no capacity can cause: checked before any re-allocation (a list that missed a
#: contact can let a particle escape, so ESCAPED is judged after the re-run instead).
NONFINITE = ErrorCode.NAN | ErrorCode.INVALID_INPUT
#: Bits of a contact list that may be missing pairs: grow that list and re-run the chunk.
LIST_OVERFLOW = (ErrorCode.NEIGHBOR_OVERFLOW | ErrorCode.CELL_OVERFLOW | ErrorCode.RADIUS_OVERFLOW
                 | ErrorCode.CONTACT_OVERFLOW | ErrorCode.WALL_LIST_OVERFLOW | ErrorCode.CANDIDATE_OVERFLOW
                 | ErrorCode.MESH_LIST_OVERFLOW)
#: Bits the runner can clear by growing a static capacity and re-running the chunk.
RETRYABLE = (LIST_OVERFLOW | ErrorCode.WALL_OVERFLOW | ErrorCode.SLOT_OVERFLOW | ErrorCode.PAIR_BUCKET_OVERFLOW
             | ErrorCode.SAT_OVERFLOW | ErrorCode.RIM_OVERFLOW | ErrorCode.MESH_SAT_OVERFLOW
             | ErrorCode.HALO_OVERFLOW)
#: Informational bits.
WARNING = ErrorCode.OUTSIDE_GRID


def error_names(bits: int) -> list[str]:
    """Host: the descriptions of the bits set in ``bits``."""
    return [text for code, text in _TEXT.items() if int(bits) & code]


def describe_errors(bits: int) -> str:
    """Host: one line naming the bits set in ``bits`` ("no error" if none)."""
    return "; ".join(error_names(bits)) or "no error"
