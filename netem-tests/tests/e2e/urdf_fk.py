"""Forward kinematics of a URDF, written from the URDF specification (not from the gateway's
code): each joint's transform is its origin (xyz, then rpy as fixed-axis roll about x, pitch
about y, yaw about z: R = Rz(yaw) Ry(pitch) Rx(roll)) followed by a rotation of q about its
axis (revolute) or nothing (fixed). Plain Python, no libraries.

Usage: urdf_fk.py FILE.urdf  (joint sets as JSON on stdin: [[q1..q7], ...], radians)
Prints: [{"flange": [[4x4]], "magnet": [[4x4]]}, ...]
"""
import json
import math
import sys
import xml.etree.ElementTree as ET


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def axis_angle(axis, q):
    n = math.sqrt(sum(v * v for v in axis))
    x, y, z = (v / n for v in axis)
    c, s, t = math.cos(q), math.sin(q), 1 - math.cos(q)
    return [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]


def homogeneous(r, t=(0.0, 0.0, 0.0)):
    return [r[0] + [t[0]], r[1] + [t[1]], r[2] + [t[2]], [0.0, 0.0, 0.0, 1.0]]


robot = ET.parse(sys.argv[1]).getroot()
joints = {}
for j in robot.findall("joint"):
    o = j.find("origin")
    xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
    r = [float(v) for v in o.get("rpy", "0 0 0").split()]
    ax = j.find("axis")
    joints[j.find("child").get("link")] = {
        "parent": j.find("parent").get("link"),
        "type": j.get("type"),
        "origin": homogeneous(rpy(*r), xyz),
        "axis": [float(v) for v in ax.get("xyz").split()] if ax is not None else None,
    }
movable = [j for j in robot.findall("joint") if j.get("type") == "revolute"]
order = {j.find("child").get("link"): i for i, j in enumerate(movable)}


def pose(link, q):
    if link not in joints:
        return homogeneous([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    j = joints[link]
    t = matmul(pose(j["parent"], q), j["origin"])
    if j["type"] == "revolute":
        t = matmul(t, homogeneous(axis_angle(j["axis"], q[order[link]])))
    return t


print(json.dumps([{"flange": pose("flange", q), "magnet": pose("magnet", q)} for q in json.load(sys.stdin)]))
