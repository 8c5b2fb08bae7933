"""Composes the frames written by `gym_carracing.py --frames DIR` and the `drivers` example into
one PNG: Gymnasium's observations (top row) above wmrun's (bottom row), scaled 3x.

    python3 benches/side_by_side.py DIR docs/img/carracing-vs-gymnasium.png

Needs only the standard library.
"""

import struct
import sys
import zlib


def read_ppm(path):
    data = open(path, "rb").read()
    parts = data.split(b"\n", 3)
    w, h = map(int, parts[1].split())
    return w, h, parts[3][-w * h * 3:]


def main():
    src, dst = sys.argv[1], sys.argv[2]
    steps = [0, 30, 60, 120]
    scale, gap = 3, 6
    rows = [[read_ppm(f"{src}/{who}_obs_{k}.ppm") for k in steps] for who in ("gym", "wmrun")]
    fw, fh = rows[0][0][0] * scale, rows[0][0][1] * scale
    W, H = len(steps) * (fw + gap) + gap, 2 * (fh + gap) + gap
    canvas = bytearray([255] * (W * H * 3))
    for r, row in enumerate(rows):
        for c, (w, h, px) in enumerate(row):
            x0, y0 = gap + c * (fw + gap), gap + r * (fh + gap)
            for y in range(fh):
                for x in range(fw):
                    s = ((y // scale) * w + x // scale) * 3
                    d = ((y0 + y) * W + x0 + x) * 3
                    canvas[d:d + 3] = px[s:s + 3]
    raw = b"".join(b"\x00" + bytes(canvas[y * W * 3:(y + 1) * W * 3]) for y in range(H))

    def chunk(t, b):
        return struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    open(dst, "wb").write(png)


if __name__ == "__main__":
    main()
