"""Warps that map pixels of an auxiliary (or reference) frame into a query frame.

Every warp is a ``Warp`` record with its mode, inlier count and a reliability verdict with the
reason; ``homography`` (OpenCV, global or local to an object) and ``colmap`` (through 3-D)
produce them, and ``auto`` picks per object and frame."""

WARPS = ("auto", "homography", "colmap")
"""The choices of ``annotate pair --warp``: how a disappeared object's mask reaches the query."""
