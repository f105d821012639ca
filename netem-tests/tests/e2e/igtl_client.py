"""An independent OpenIGTLink peer for the site's server (issue #16): PyPI's pyigtl as the
client Slicer users script with, and the protocol read by hand with struct and crcmod (every
message's CRC-64 checked, the STATUS and POSITION bodies pyigtl does not read).

Usage: igtl_client.py PORT  -> JSON on stdout.
"""
import json
import socket
import struct
import sys
import time

import crcmod
import pyigtl

HOST, PORT = "127.0.0.1", int(sys.argv[1])
out = {}

client = pyigtl.OpenIGTLinkClient(host=HOST, port=PORT)
# The magnet's device also carries POSITION, which pyigtl keeps under the same name (and reads
# as its own point list): wait for the TRANSFORM.
kinds = {"FluoroA": "IMAGE", "FluoroB": "IMAGE", "MagnetToRobotBase": "TRANSFORM", "TipToRobotBase": "TRANSFORM"}
for device in ["FluoroA", "FluoroB", "MagnetToRobotBase"] + sys.argv[2:]:
    m, end = None, time.time() + 15
    while time.time() < end and (m is None or m._message_type != kinds[device]):
        m = client.wait_for_message(device, timeout=1)
    if m is None:
        out[device] = None
    elif m._message_type == "IMAGE":
        out[device] = {
            "type": "IMAGE",
            "shape": list(m.image.shape),
            "dtype": str(m.image.dtype),
            "ijk_to_world": m.ijk_to_world_matrix.tolist(),
            "coordinates": m.world_coordinate_system,
            "pixels_hex": m.image.astype(">u2").tobytes().hex(),
            "timestamp": m.timestamp,
        }
    else:
        out[device] = {"type": m._message_type, "matrix": m.matrix.tolist(), "timestamp": m.timestamp}
client.stop()

# By hand: headers, CRCs, STATUS and POSITION.
crc64 = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)
s = socket.create_connection((HOST, PORT), timeout=5)


def recv(n):
    b = b""
    while len(b) < n:
        chunk = s.recv(n - len(b))
        if not chunk:
            raise EOFError("closed")
        b += chunk
    return b


seen, bad_crc, status, position = {}, 0, None, None
end = time.time() + 5
while time.time() < end and (status is None or position is None or len(seen) < 4):
    version, kind, device, stamp, size, crc = struct.unpack(">H12s20sQQQ", recv(58))
    body = recv(size)
    if crc64(body) != crc:
        bad_crc += 1
    kind, device = kind.rstrip(b"\0").decode(), device.rstrip(b"\0").decode()
    key = kind + ":" + device
    seen[key] = seen.get(key, 0) + 1
    if kind == "STATUS":
        code, subcode = struct.unpack(">Hq", body[:10])
        status = {
            "code": code,
            "subcode": subcode,
            "name": body[10:30].rstrip(b"\0").decode(),
            "text": body[30:].split(b"\0")[0].decode(),
        }
    if kind == "POSITION" and size == 28:
        position = list(struct.unpack(">7f", body))
s.close()
out["raw"] = {"seen": seen, "bad_crc": bad_crc, "status": status, "position": position}

# A client that sends garbage is closed; one that sends a well-formed message is not.
bad = socket.create_connection((HOST, PORT), timeout=5)
bad.sendall(b"\x00\x09" + b"X" * 56)
closed = False
deadline = time.time() + 5
try:
    while time.time() < deadline:
        if not bad.recv(65536):
            closed = True
            break
except (ConnectionResetError, BrokenPipeError):
    closed = True
except socket.timeout:
    pass
out["garbage_closed"] = closed
good = socket.create_connection((HOST, PORT), timeout=5)
text = b"no motion from here"
body = struct.pack(">HH", 3, len(text)) + text
good.sendall(struct.pack(">H12s20sQQQ", 1, b"STRING", b"Slicer", 0, len(body), crc64(body)) + body)
try:
    got = good.recv(58)
    out["well_formed_served"] = len(got) > 0
except socket.timeout:
    out["well_formed_served"] = False
good.close()
print(json.dumps(out))
