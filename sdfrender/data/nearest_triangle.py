"""Exact distances from points to the nearest of many triangles: a bounded traversal of an AABB tree in Dr.Jit.

The tree is implicit: triangles sorted by the Morton code of their centres,
two to a leaf, each box the union of the two below it. All points traverse
it together, level by level (a wavefront): a (point, box) pair is kept while
the box is within the point's upper bound on its distance, and at the leaves
the distance to every kept triangle is computed in float64 (the closest
point by Ericson's regions) and the least one taken per point; a pair is
first dropped when the distance to the triangle's plane alone exceeds the
bound (most leaf pairs next to CAD slivers, whose boxes are loose). Above
the last three levels, packets of 16 consecutive points descend instead of
single points, which shares the upper levels' work.

The bounds make the traversal cheap, and they come from neighbours. In
Morton order nearby points are next to each other, so every 16th point is
solved first (every 16th of those before it, and so on down to a few dozen
points that visit every leaf); each point is then bounded by its distance to
the nearest triangles of the two solved points around it, which is its exact
distance for most points. libigl's depth-first search, which starts
without a bound, opens many more boxes next to the long, overlapping slivers
of CAD meshes (bench/HISTORY.md compares the two).
"""

from __future__ import annotations

import numpy as np

from sdfrender.data.morton_order import morton_code_in_box

TRIANGLES_PER_LEAF = 2  # faster than 4 or 8: fewer distances per kept leaf
POINTS_PER_PACKET = 16  # the upper levels are descended by packets of consecutive points
POINT_LEVELS = 3  # ... down to 3 levels above the leaves, then point by point
SOLVED_STRIDE = 16  # each level solves every 16th point of the next one first
_FAR_CORNER = 1e6  # padding triangles: a point far from everything, never the nearest
_BOUND_SLACK = 1e-9  # relative, so that rounding never prunes the nearest box
_PLANE_ROUNDING = 1e-12  # relative slack of a plane distance, far above float64 rounding


def nearest_triangle_distance(corners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest triangle of ``corners`` (F, 3, 3); exact in float64.

    Any order of points gives the same distances; a spatially coherent one
    (Morton order) makes the neighbours' bounds tight and the search fast."""
    import drjit as dr
    from drjit.llvm import Float64, UInt32

    from sdfrender.utils.llvm_backend import require_llvm_backend

    require_llvm_backend()
    if len(points) == 0:
        return np.zeros(0)
    tree = _TriangleTree(np.asarray(corners, np.float64))
    point = [Float64(np.ascontiguousarray(points[:, axis], np.float64)) for axis in range(3)]
    levels = max(0, int(np.ceil(np.log(len(points) / 64) / np.log(SOLVED_STRIDE))))
    strides = [SOLVED_STRIDE**k for k in range(levels, -1, -1)]  # e.g. 4096, 256, 16, 1: about 64 points first
    nearest = None
    for level, stride in enumerate(strides):
        index = dr.arange(UInt32, 0, len(points), stride)
        at = [dr.gather(Float64, point[axis], index) for axis in range(3)]
        if nearest is None:
            bound = dr.full(Float64, np.inf, dr.width(index))  # the first few points visit every leaf
        else:
            bound = _distance_to_neighbours_nearest(tree, at, index, nearest, strides[level - 1])
        squared, nearest = tree.search(at, bound * (1.0 + _BOUND_SLACK) + 1e-300)
    return np.sqrt(squared.numpy())


def _distance_to_neighbours_nearest(tree, at, index, nearest, solved_stride):
    """Per point, the squared distance to the nearest triangles of the two solved points around it."""
    import drjit as dr

    solved = index // solved_stride
    last = dr.width(nearest) - 1
    before = dr.gather(type(index), nearest, solved)
    after = dr.gather(type(index), nearest, dr.minimum(solved + 1, last))
    return dr.minimum(tree.squared_distance(at, before), tree.squared_distance(at, after))


class _TriangleTree:
    """Triangles in Morton order of their centres, and the boxes of an implicit binary tree over their leaves."""

    def __init__(self, corners: np.ndarray):
        from drjit.llvm import Float64

        centre = corners.mean(axis=1)
        order = np.argsort(morton_code_in_box(centre))
        leaves = 1 << int(np.ceil(np.log2(max(1, -(-len(corners) // TRIANGLES_PER_LEAF)))))
        padding = leaves * TRIANGLES_PER_LEAF - len(corners)
        corners = np.concatenate([corners[order], np.full((padding, 3, 3), _FAR_CORNER)])
        self.depth = leaves.bit_length() - 1
        self.corners = [Float64(np.ascontiguousarray(corners[:, k // 3, k % 3])) for k in range(9)]
        low = corners.min(axis=1).reshape(leaves, TRIANGLES_PER_LEAF, 3).min(axis=1)
        high = corners.max(axis=1).reshape(leaves, TRIANGLES_PER_LEAF, 3).max(axis=1)
        lows, highs = [low], [high]
        while len(low) > 1:
            low, high = np.minimum(low[0::2], low[1::2]), np.maximum(high[0::2], high[1::2])
            lows.append(low)
            highs.append(high)
        low, high = np.concatenate(lows[::-1]), np.concatenate(highs[::-1])  # heap order: node i has children 2i+1, 2i+2
        self.low = [Float64(np.ascontiguousarray(low[:, axis])) for axis in range(3)]
        self.high = [Float64(np.ascontiguousarray(high[:, axis])) for axis in range(3)]
        self.planes = [Float64(np.ascontiguousarray(column)) for column in _planes(corners).T]

    def _descend(self, low, high, bound, item, node, levels):
        """(item, node) pairs one level down per level, kept while the node's box is within the item's bound."""
        import drjit as dr
        from drjit.llvm import Float64, UInt32

        for _ in range(levels):
            child = dr.arange(UInt32, 2 * dr.width(item))
            child_item = dr.gather(UInt32, item, child >> 1)
            child_node = 2 * dr.gather(UInt32, node, child >> 1) + 1 + (child & 1)
            kept = dr.compress(self._gap(low, high, child_item, child_node) <= dr.gather(Float64, bound, child_item))
            item, node = dr.gather(UInt32, child_item, kept), dr.gather(UInt32, child_node, kept)
            dr.eval(item, node)
        return item, node

    def _gap(self, low, high, item, node, active=True):
        """Squared distance between the boxes [low, high] of ``item`` and the boxes of ``node``."""
        import drjit as dr
        from drjit.llvm import Float64

        gap = 0.0
        for axis in range(3):
            below = dr.gather(Float64, self.low[axis], node, active) - dr.gather(Float64, high[axis], item, active)
            above = dr.gather(Float64, low[axis], item, active) - dr.gather(Float64, self.high[axis], node, active)
            outside = dr.maximum(dr.maximum(below, above), 0.0)
            gap += outside * outside
        return gap

    def squared_distance(self, at, triangle):
        """Squared distance from points ``at`` to the triangles ``triangle`` (tree order), lane by lane."""
        import drjit as dr
        from drjit.llvm import Float64

        corner = [dr.gather(Float64, self.corners[k], triangle) for k in range(9)]
        return _point_triangle_squared_distance(at, corner[0:3], corner[3:6], corner[6:9])

    def _near_planes(self, at, bound, point, triangle):
        """The (point, triangle) pairs whose plane distance, less its margin (see :func:`_planes`), is within the bound."""
        import drjit as dr
        from drjit.llvm import Float64, UInt32

        plane = [dr.gather(Float64, self.planes[k], triangle) for k in range(5)]
        along_normal = plane[0] * dr.gather(Float64, at[0], point) + plane[1] * dr.gather(Float64, at[1], point)
        along_normal += plane[2] * dr.gather(Float64, at[2], point)
        gap = dr.abs(along_normal - plane[3]) - plane[4] - _PLANE_ROUNDING * (dr.abs(along_normal) + dr.abs(plane[3]))
        gap = dr.maximum(gap, 0.0)
        kept = dr.compress(gap * gap <= dr.gather(Float64, bound, point))
        return dr.gather(UInt32, point, kept), dr.gather(UInt32, triangle, kept)

    def search(self, at, bound):
        """Squared distance to, and index of, the nearest triangle of each point, given upper bounds on its square.

        The upper levels are descended by packets of 16 consecutive points (the
        box around them against the largest of their bounds), which then split
        into their points: 16 times fewer pairs where boxes are large."""
        import drjit as dr
        from drjit.llvm import Float64, UInt32

        count = dr.width(at[0])
        packet_levels = max(0, self.depth - POINT_LEVELS)
        low, high, packet_bound = _packets(at, bound)
        packets = dr.width(packet_bound)
        packet, node = self._descend(low, high, packet_bound, dr.arange(UInt32, packets), dr.zeros(UInt32, packets), packet_levels)
        lane = dr.arange(UInt32, dr.width(packet) * POINTS_PER_PACKET)
        point = dr.gather(UInt32, packet, lane // POINTS_PER_PACKET) * POINTS_PER_PACKET + lane % POINTS_PER_PACKET
        node = dr.gather(UInt32, node, lane // POINTS_PER_PACKET)
        real = point < count
        kept = dr.compress(real & (self._gap(at, at, point, node, real) <= dr.gather(Float64, bound, point, real)))
        point, node = dr.gather(UInt32, point, kept), dr.gather(UInt32, node, kept)
        point, node = self._descend(at, at, bound, point, node, self.depth - packet_levels)
        pair = dr.arange(UInt32, dr.width(point) * TRIANGLES_PER_LEAF)
        pair_point = dr.gather(UInt32, point, pair // TRIANGLES_PER_LEAF)
        leaf = dr.gather(UInt32, node, pair // TRIANGLES_PER_LEAF) - ((1 << self.depth) - 1)
        triangle = leaf * TRIANGLES_PER_LEAF + pair % TRIANGLES_PER_LEAF
        pair_point, triangle = self._near_planes(at, bound, pair_point, triangle)
        squared = self.squared_distance([dr.gather(Float64, at[axis], pair_point) for axis in range(3)], triangle)
        least = dr.full(Float64, np.inf, count)
        dr.scatter_reduce(dr.ReduceOp.Min, least, squared, pair_point)
        nearest = dr.zeros(UInt32, count)
        dr.scatter(nearest, triangle, pair_point, squared == dr.gather(Float64, least, pair_point))
        dr.eval(least, nearest)
        return least, nearest


def _packets(at, bound):
    """Boxes around consecutive runs of POINTS_PER_PACKET points, and the largest bound of each run."""
    import drjit as dr
    from drjit.llvm import Float64

    padding = -dr.width(at[0]) % POINTS_PER_PACKET
    runs = [np.pad(at[axis].numpy(), (0, padding), mode="edge").reshape(-1, POINTS_PER_PACKET) for axis in range(3)]
    largest = np.pad(bound.numpy(), (0, padding), mode="edge").reshape(-1, POINTS_PER_PACKET).max(axis=1)
    return [Float64(run.min(axis=1)) for run in runs], [Float64(run.max(axis=1)) for run in runs], Float64(largest)


def _planes(corners: np.ndarray) -> np.ndarray:
    """Per triangle (F, 3, 3): unit normal n, offset n . a and margin max |n . (b - a)|, |n . (c - a)|, as (F, 5).

    |n . p - offset| - margin is at most the distance from p to the triangle,
    even where rounding tilts n off a sliver's true normal: the triangle lies
    within the margin of the plane. A degenerate triangle has n = 0, so every
    point is within its bound."""
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    offset = np.einsum("ij,ij->i", normal, corners[:, 0])
    spread = np.abs(np.einsum("fij,fj->fi", corners[:, 1:] - corners[:, :1], normal)).max(axis=1)
    return np.column_stack([normal, offset, spread])


def _point_triangle_squared_distance(p, a, b, c):
    """Squared distance from p to triangle abc (lists of x, y, z arrays): Ericson's closest-point regions.

    An edge region needs an edge of non-zero length (Ericson's tests pick a
    zero-length edge's region, where its corner is not the closest point), so
    triangles with repeated corners give the distance to their segment."""
    import drjit as dr

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    def minus(u, v):
        return [u[k] - v[k] for k in range(3)]

    ab, ac = minus(b, a), minus(c, a)
    ap, bp, cp = minus(p, a), minus(p, b), minus(p, c)
    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    area = va + vb + vc  # |ab x ac|^2
    v, w = dr.select(area > 0.0, vb / area, 0.0), dr.select(area > 0.0, vc / area, 0.0)  # inside the face
    ab_squared, ac_squared, bc_squared = d1 - d3, d2 - d6, (d4 - d3) + (d5 - d6)
    regions = [  # (where, v, w), from the lowest priority to the highest: Ericson's tests in reverse
        ((va <= 0.0) & (d4 - d3 >= 0.0) & (d5 - d6 >= 0.0) & (bc_squared > 0.0), None, (d4 - d3) / bc_squared),  # edge bc
        ((vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0) & (ac_squared > 0.0), 0.0, d2 / ac_squared),  # edge ac
        ((d6 >= 0.0) & (d5 <= d6), 0.0, 1.0),  # corner c
        ((vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0) & (ab_squared > 0.0), d1 / ab_squared, 0.0),  # edge ab
        ((d3 >= 0.0) & (d4 <= d3), 1.0, 0.0),  # corner b
        ((d1 <= 0.0) & (d2 <= 0.0), 0.0, 0.0),  # corner a
    ]
    for where, region_v, region_w in regions:
        v = dr.select(where, 1.0 - region_w if region_v is None else region_v, v)
        w = dr.select(where, region_w, w)
    offset = [p[k] - (a[k] + v * ab[k] + w * ac[k]) for k in range(3)]
    return dot(offset, offset)
