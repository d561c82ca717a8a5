"""An X window dump (xwd -root, 24/32-bit TrueColor ZPixmap) as a PNG, with the standard library
only: the viewer screenshot's converter, for machines without ImageMagick."""
import struct
import sys
import zlib


def read_xwd(data):
    fields = struct.unpack(">25I", data[:100])
    header_size, _, _, depth, width, height = fields[0], fields[1], fields[2], fields[3], fields[4], fields[5]
    byte_order, bits_per_pixel, bytes_per_line, ncolors = fields[7], fields[11], fields[12], fields[19]
    red_mask, green_mask, blue_mask = fields[13], fields[14], fields[15]
    if bits_per_pixel != 32 or depth < 24:
        sys.exit(f"expected a 24/32-bit TrueColor dump, got depth {depth}, {bits_per_pixel} bits per pixel")
    pixels = data[header_size + ncolors * 12:]
    shift = lambda mask: (mask & -mask).bit_length() - 1
    shifts = [shift(m) for m in (red_mask, green_mask, blue_mask)]
    fmt = "<I" if byte_order == 0 else ">I"
    rows = []
    for y in range(height):
        line = pixels[y * bytes_per_line:y * bytes_per_line + width * 4]
        row = bytearray(b"\x00")
        for (value,) in struct.iter_unpack(fmt, line):
            row += bytes((value >> s) & 0xFF for s in shifts)
        rows.append(bytes(row))
    return width, height, b"".join(rows)


def write_png(path, width, height, raw):
    chunk = lambda kind, body: struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


if __name__ == "__main__":
    with open(sys.argv[1], "rb") as f:
        width, height, raw = read_xwd(f.read())
    write_png(sys.argv[2], width, height, raw)
