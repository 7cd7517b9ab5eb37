#!/usr/bin/env python3
"""Writes semapp's built-in example scene (pure standard library, deterministic).

A 40 m x 30 m courtyard at 0.1 m per pixel, drawn in the 13-class legend:
a building with an entrance, a road with a crossing (intersection zone),
sidewalks, a sitting area, stairs, trees on grass with shade, and 40
pedestrians walking between the entrance, the sidewalk ends, the crossing,
the stairs and the benches (some of them sit for a while).

    python3 examples/tiny/make_example.py   # rewrites the files beside it
"""
import math
import os
import random
import struct
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))
M_PER_PX = 0.1
W, H = 400, 300  # pixels

LEGEND = [
    ("background", (0, 0, 0)), ("bicycle road", (255, 204, 51)),
    ("building", (189, 189, 189)), ("entrance", (255, 255, 255)),
    ("grass", (61, 245, 61)), ("obstacle", (0, 0, 0)), ("parking", (255, 0, 204)),
    ("pedestrian road", (42, 125, 209)), ("tree", (9, 117, 45)),
    ("vehicle road", (250, 50, 83)), ("sitting area", (0, 255, 200)),
    ("stairs", (255, 145, 0)), ("intersection zone", (151, 77, 255)),
    ("shaded area", (86, 50, 0)),
]
C = dict(LEGEND)

# Rectangles in metres: (x0, y0, x1, y1, class), painted in order.
RECTS = [
    (0, 0, 40, 30, "grass"),
    (0, 0, 15, 10, "building"),
    (0, 15, 40, 18, "pedestrian road"),      # north sidewalk
    (0, 18, 40, 24, "vehicle road"),
    (0, 24, 40, 27, "pedestrian road"),      # south sidewalk
    (20, 18, 24, 24, "intersection zone"),   # the crossing
    (6, 10, 10, 15, "pedestrian road"),      # entrance path
    (7, 9.4, 9, 10, "entrance"),
    (28, 8, 36, 15, "pedestrian road"),      # plaza
    (30, 9, 34, 12, "sitting area"),
    (34, 27, 38, 30, "stairs"),
    (0, 27, 3, 30, "parking"),
    (15, 27, 19, 30, "bicycle road"),
    (38, 0, 40, 8, "obstacle"),
]
TREES = [(20, 5, 2.0), (25, 11, 1.5), (3, 12.5, 1.2)]  # centre x, y, radius (m)


def png(path, width, height, rows, rgba):
    """Minimal PNG writer: 8-bit RGB or RGBA, no interlace."""
    raw = b"".join(b"\x00" + bytes(r) for r in rows)
    def chunk(tag, data):
        c = struct.pack(">I", len(data)) + tag + data
        return c + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    ctype = 6 if rgba else 2
    ihdr = struct.pack(">IIBBBBB", width, height, 8, ctype, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def draw_map():
    cls = [["grass"] * W for _ in range(H)]
    for x0, y0, x1, y1, name in RECTS:
        for py in range(int(y0 / M_PER_PX), int(y1 / M_PER_PX)):
            for px in range(int(x0 / M_PER_PX), int(x1 / M_PER_PX)):
                cls[py][px] = name
    shade = [[0] * W for _ in range(H)]
    for cx, cy, r in TREES:
        for py in range(H):
            for px in range(W):
                x, y = (px + 0.5) * M_PER_PX, (py + 0.5) * M_PER_PX
                d = math.hypot(x - cx, y - cy)
                if d <= r:
                    cls[py][px] = "tree"
                # Shade falls south-east of the canopy.
                if math.hypot(x - cx - 0.8 * r, y - cy - 0.8 * r) <= 1.3 * r:
                    shade[py][px] = 255
    rows = [[v for name in row for v in C[name]] for row in cls]
    png(os.path.join(HERE, "tiny_colors.png"), W, H, rows, False)
    srows = [[v for a in row for v in ((86, 50, 0, a) if a else (255, 255, 255, 0))]
             for row in shade]
    png(os.path.join(HERE, "tiny_shades.png"), W, H, srows, True)
    with open(os.path.join(HERE, "labelmap.txt"), "w") as f:
        f.write("# label:color_rgb:parts:actions\n")
        for name, (r, g, b) in LEGEND:
            f.write(f"{name}:{r},{g},{b}::\n")


# Way-points (metres) of the walkable network.
P = {
    "door": (8, 10.2), "path": (8, 16.5), "west_n": (0.2, 16.5), "east_n": (39.8, 16.5),
    "cross_n": (22, 16.5), "cross_s": (22, 25.5), "west_s": (0.2, 25.5),
    "east_s": (33, 25.5), "stairs": (36, 29.8), "plaza": (32, 14), "bench": (32, 10.5),
}
ROUTES = [
    ["door", "path", "west_n"], ["door", "path", "cross_n", "cross_s", "west_s"],
    ["west_n", "cross_n", "east_n"], ["east_n", "cross_n", "path", "door"],
    ["west_s", "cross_s", "east_s", "stairs"], ["stairs", "east_s", "cross_s", "cross_n", "plaza", "bench"],
    ["door", "path", "cross_n", "plaza", "bench"], ["west_n", "path", "door"],
    ["east_s", "cross_s", "cross_n", "east_n"],
]


def walk(rng, route, t0):
    """Samples at 5 Hz along a route, with lateral offset and jitter; sits at benches."""
    speed = rng.gauss(1.3, 0.15)
    off = rng.uniform(-0.8, 0.8)
    out, t = [], t0
    for a, b in zip(route, route[1:]):
        (ax, ay), (bx, by) = P[a], P[b]
        dist = math.hypot(bx - ax, by - ay)
        nx, ny = (-(by - ay) / dist, (bx - ax) / dist) if dist else (0, 0)
        steps = max(1, int(dist / speed / 0.2))
        for k in range(steps):
            f = k / steps
            out.append((t, ax + f * (bx - ax) + off * nx + rng.gauss(0, 0.03),
                        ay + f * (by - ay) + off * ny + rng.gauss(0, 0.03)))
            t += 0.2
    x, y = P[route[-1]]
    stay = rng.uniform(8, 20) if route[-1] == "bench" else 0.2
    for _ in range(int(stay / 0.2)):
        out.append((t, x + off * 0.5 + rng.gauss(0, 0.02), y + rng.gauss(0, 0.02)))
        t += 0.2
    return out


def write_tracks():
    rng = random.Random(42)
    with open(os.path.join(HERE, "tracks.csv"), "w") as f:
        f.write("track_id,t_s,x_m,y_m\n")
        for tid in range(40):
            route = ROUTES[tid % len(ROUTES)]
            for t, x, y in walk(rng, route, t0=tid * 3.0):
                x = min(max(x, 0.05), 39.95)
                y = min(max(y, 0.05), 29.95)
                f.write(f"{tid},{t:.1f},{x:.3f},{y:.3f}\n")


if __name__ == "__main__":
    draw_map()
    write_tracks()
