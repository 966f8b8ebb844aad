"""The ST-P3 bird's-eye-view grid and a vectorised, cv2-exact point-in-rasterised-polygon test.

ST-P3 (OpenDriveLab/ST-P3 `stp3/metrics.py`, `stp3/datas/NuscenesData.py`) and UniAD / VAD after it:
  - grid: x and y over [-50, 50) m at 0.5 m, 200 x 200 cells; row index = forward x, column index = left y.
    `bx = -49.75` (the centre of cell 0), `dx = 0.5`.
  - agents: box corners -> `np.round((p - bx + dx / 2) / dx)` -> `cv2.fillPoly(grid, [pts(col, row)], 1)`.
  - ego: the 4.084 m x 1.85 m box, its centre 0.5 m ahead of the waypoint, never rotated, rasterised ONCE at the
    origin with `skimage.draw.polygon` on `(p - bx) / dx` (cell centres inside the box: 8 rows x 4 columns), then
    shifted per waypoint by `waypoint / dx`, truncated with `astype(np.int32)` and clipped to [0, 199].

We never build the 200 x 200 occupancy: a cell is occupied iff some agent's rasterised polygon covers it, so we test
the 32 ego cells against each nearby agent's polygon directly. `covers()` reproduces `cv2.fillPoly` (lineType 8,
shift 0) exactly for polygons inside the grid: the scan-line fill in 16.16 fixed point (`FillEdgeCollection`) plus
the 8-connected Bresenham outline (`LineIterator`) that `CollectPolyEdges` draws. It is checked against pixels
written by OpenCV 5.1 in tests/test_metrics_raster.py. One known difference: cv2 clips an outline edge that leaves
the image before walking it, which can move that edge's pixels by one cell; only cells on the grid border are
affected.
"""

from __future__ import annotations

import numpy as np

GRID_MIN, GRID_MAX, GRID_RES = -50.0, 50.0, 0.5  # m; ST-P3 / UniAD / VAD X_BOUND = Y_BOUND = [-50, 50, 0.5]
GRID_N = int(round((GRID_MAX - GRID_MIN) / GRID_RES))  # 200
BX = GRID_MIN + GRID_RES / 2.0  # -49.75: gen_dx_bx's bx, the centre of cell 0
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85  # m; ST-P3 cfg.EGO.HEIGHT / WIDTH, UniAD / VAD constants
EGO_FORWARD_OFFSET = 0.5  # m; the box centre sits this far ahead of the waypoint (rear-axle reference)
XY_SHIFT = 16  # cv2 drawing.cpp fixed point


def ego_cells() -> np.ndarray:
    """[32, 2] (row, col) cells of the ego box at the origin: skimage.draw.polygon keeps cells whose centre is inside."""
    x_lo, x_hi = -EGO_LENGTH / 2 + EGO_FORWARD_OFFSET, EGO_LENGTH / 2 + EGO_FORWARD_OFFSET
    y_lo, y_hi = -EGO_WIDTH / 2, EGO_WIDTH / 2
    r_lo, r_hi = (x_lo - BX) / GRID_RES, (x_hi - BX) / GRID_RES  # 96.416, 104.584
    c_lo, c_hi = (y_lo - BX) / GRID_RES, (y_hi - BX) / GRID_RES  # 97.65, 101.35
    rows = np.arange(int(np.ceil(r_lo)), int(np.floor(r_hi)) + 1)
    cols = np.arange(int(np.ceil(c_lo)), int(np.floor(c_hi)) + 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], axis=-1)


EGO_CELLS = ego_cells()


def shift_ego_cells(points: np.ndarray) -> np.ndarray:
    """points [..., 2] (x fwd, y left, m) -> [..., 32, 2] int (row, col) cells, as ST-P3's evaluate_single_coll.

    `(cells + p / dx).astype(int32)` truncates toward zero, then clips to the grid. Values are bounded first so the
    int cast cannot overflow; that changes nothing, since anything that far out clips to the same border cell.
    """
    shift = np.clip(points / GRID_RES, -1e6, 1e6)  # [..., 2]
    cells = (EGO_CELLS + shift[..., None, :]).astype(np.int64)  # trunc toward zero, as astype(np.int32)
    return np.clip(cells, 0, GRID_N - 1)


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Rotated box corners in metres: arrays [...] -> [..., 4, 2] (x, y), in cyclic order."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    lx = hl[..., None] * sx  # [..., 4]
    ly = hw[..., None] * sy
    cx = np.asarray(x)[..., None] + c[..., None] * lx - s[..., None] * ly
    cy = np.asarray(y)[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([cx, cy], axis=-1)


def agent_polygon_cells(corners: np.ndarray) -> np.ndarray:
    """[..., 4, 2] metres (x, y) -> [..., 4, 2] int (row, col): ST-P3's `np.round((p - bx + dx/2) / dx)`."""
    # Bounded before the cast: a corner 1e6 cells away rasterises outside the grid either way.
    return np.clip(np.round((corners - BX + GRID_RES / 2.0) / GRID_RES), -1e6, 1e6).astype(np.int64)


def _bresenham_hit(px, py, x0, y0, x1, y1):
    """Is pixel (px, py) on cv2's 8-connected line from (x0, y0) to (x1, y1)? All int arrays, broadcast."""
    swap = x0 > x1  # LineIterator(leftToRight=True) always walks from the left end
    sx0, sy0 = np.where(swap, x1, x0), np.where(swap, y1, y0)
    sx1, sy1 = np.where(swap, x0, x1), np.where(swap, y0, y1)
    ddx, ddy = sx1 - sx0, sy1 - sy0  # ddx >= 0
    x_major = ddx >= np.abs(ddy)  # cv2 swaps axes when dy > dx
    big = np.where(x_major, ddx, np.abs(ddy))
    small = np.where(x_major, np.abs(ddy), ddx)
    major_sign = np.where(x_major, 1, np.where(ddy < 0, -1, 1))
    minor_sign = np.where(x_major, np.where(ddy < 0, -1, 1), 1)
    k = np.where(x_major, px - sx0, py - sy0) * major_sign  # steps along the major axis
    minor = np.where(x_major, py - sy0, px - sx0) * minor_sign
    safe = np.maximum(big, 1)
    # Bresenham with err0 = D - 2d steps the minor axis after step j iff err_j < 0; in closed form the minor offset
    # after k steps is ceil((2kd - D) / 2D), i.e. k*d/D rounded half toward the start point.
    num = 2 * k * small - big
    m = -((-num) // (2 * safe))  # ceil division for ints
    return (k >= 0) & (k <= big) & (minor == np.where(big == 0, 0, m))


def _clip_line(x1, y1, x2, y2, size):
    """cv2 clipLine on int arrays: returns clipped endpoints and whether any part lies in the image."""
    right = bottom = size - 1
    x1, y1, x2, y2 = (np.asarray(v, dtype=np.int64).copy() for v in (x1, y1, x2, y2))

    def code(x, y, with_y=True):
        c = (x < 0).astype(np.int64) + (x > right) * 2
        return c + (y < 0) * 4 + (y > bottom) * 8 if with_y else c

    c1, c2 = code(x1, y1), code(x2, y2)
    todo = ((c1 & c2) == 0) & ((c1 | c2) != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        # C evaluates each endpoint in turn, the second using the already clipped first one.
        m = todo & ((c1 & 12) != 0)
        a = np.where(c1 < 8, 0, bottom)
        nx1 = x1 + np.trunc((a - y1).astype(float) * (x2 - x1) / (y2 - y1)).astype(np.int64)
        x1, y1 = np.where(m, nx1, x1), np.where(m, a, y1)
        c1 = np.where(m, code(x1, y1, False), c1)
        m = todo & ((c2 & 12) != 0)
        a = np.where(c2 < 8, 0, bottom)
        nx2 = x2 + np.trunc((a - y2).astype(float) * (x2 - x1) / (y2 - y1)).astype(np.int64)
        x2, y2 = np.where(m, nx2, x2), np.where(m, a, y2)
        c2 = np.where(m, code(x2, y2, False), c2)
        todo2 = todo & ((c1 & c2) == 0) & ((c1 | c2) != 0)
        m = todo2 & (c1 != 0)
        a = np.where(c1 == 1, 0, right)
        ny1 = y1 + np.trunc((a - x1).astype(float) * (y2 - y1) / (x2 - x1)).astype(np.int64)
        x1, y1 = np.where(m, a, x1), np.where(m, ny1, y1)
        c1 = np.where(m, 0, c1)
        m = todo2 & (c2 != 0)
        a = np.where(c2 == 1, 0, right)
        ny2 = y2 + np.trunc((a - x2).astype(float) * (y2 - y1) / (x2 - x1)).astype(np.int64)
        x2, y2 = np.where(m, a, x2), np.where(m, ny2, y2)
        c2 = np.where(m, 0, c2)
    return x1, y1, x2, y2, (c1 | c2) == 0


def covers(px: np.ndarray, py: np.ndarray, qx: np.ndarray, qy: np.ndarray, size: int = GRID_N) -> np.ndarray:
    """Would `cv2.fillPoly(img, [q], 1)` set pixel (px, py)? (cv2 image coords: x = column, y = row.)

    px, py: int [..., P]; qx, qy: int [..., V] polygon vertices (broadcast against [..., 1, V]). Returns bool [..., P].
    """
    px, py = px[..., None], py[..., None]  # [..., P, 1]
    x0, y0 = qx[..., None, :], qy[..., None, :]  # [..., 1, V]
    x1, y1 = np.roll(qx, -1, axis=-1)[..., None, :], np.roll(qy, -1, axis=-1)[..., None, :]
    # cv2's LineIterator clips an edge to the image before walking it, which can move its pixels.
    cx0, cy0, cx1, cy1, visible = _clip_line(x0, y0, x1, y1, size)
    on_outline = (_bresenham_hit(px, py, cx0, cy0, cx1, cy1) & visible).any(axis=-1)  # [..., P]

    # Scan-line fill: an edge is active on rows [y_top, y_bottom); its x at row y is x_top<<16 + (y - y_top)*dx,
    # dx = ((x_bot - x_top) << 16) / (y_bot - y_top) truncated toward zero (C int division).
    top_is_0 = y0 < y1
    xt, yt = np.where(top_is_0, x0, x1), np.where(top_is_0, y0, y1)
    xb, yb = np.where(top_is_0, x1, x0), np.where(top_is_0, y1, y0)
    h = yb - yt  # >= 0; 0 for horizontal edges, which cv2 skips
    num = (xb - xt) << XY_SHIFT
    den = np.maximum(h, 1)
    fdx = np.sign(num) * (np.abs(num) // den)
    active = (h > 0) & (py >= yt) & (py < yb)  # [..., P, V]
    xfix = (xt << XY_SHIFT) + (py - yt) * fdx
    big = np.iinfo(np.int64).max
    xs = np.sort(np.where(active, xfix, big), axis=-1)  # active edges sorted by x; cv2 fills pairs (0,1), (2,3)
    inside = np.zeros(on_outline.shape, dtype=bool)
    for a in range(0, xs.shape[-1] - 1, 2):
        lo, hi = xs[..., a], xs[..., a + 1]
        ok = hi != big
        inside |= ok & (px[..., 0] >= ((lo + (1 << XY_SHIFT) - 1) >> XY_SHIFT)) & (px[..., 0] <= (np.where(ok, hi, 0) >> XY_SHIFT))
    return on_outline | inside


def rasterise(qx, qy, shape=(GRID_N, GRID_N)) -> np.ndarray:
    """A full occupancy grid for one polygon (slow path, for tests and plots): bool [rows, cols].

    Only cells inside the vertices' bounding box are tested: cv2 writes nothing outside it.
    """
    qx, qy = np.asarray(qx), np.asarray(qy)
    grid = np.zeros(shape, dtype=bool)
    r0, r1 = max(int(qy.min()), 0), min(int(qy.max()), shape[0] - 1)
    c0, c1 = max(int(qx.min()), 0), min(int(qx.max()), shape[1] - 1)
    if r0 > r1 or c0 > c1:
        return grid
    rows, cols = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
    hit = covers(cols.ravel(), rows.ravel(), qx, qy, size=shape[0])
    grid[r0 : r1 + 1, c0 : c1 + 1] = hit.reshape(rows.shape)
    return grid
