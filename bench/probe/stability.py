"""Two stability checks of answered poses, from `bench probe ... --inliers` output.

For each photo with an answer, on the inliers of one PnP on the guided matches at the answer
(refitted here with OpenCV's iterative PnP):

- *split halves*: the inliers split in two halves three ways (left / right of the median column,
  top / bottom of the median row, near / far of the median depth), each half refitted; the
  camera centre's largest move over the six halves;
- *a pose 25 cm away*: the centre moved 25 cm in each of 26 directions (the cube's faces, edges
  and corners), the camera turned to fit the inliers' bearings from there (Kabsch), and the
  largest share of the inliers still within 2 px.

A pose that rests on support it does not determine should move more in the first and keep more
in the second. Measured in docs/benchmarks.md 0p: neither tells the one wrong ORB answer of four
sets from the right ones.

    .venv-bench/bin/python bench/probe/stability.py PROBE.json [PROBE.json ...]
"""

import json
import sys

import cv2
import numpy as np

THRESHOLD_PX = 2.0
AWAY_M = 0.25


def fit(points, uv, k, guess=None):
    """(rvec, tvec) of camera_from_world, and the camera centre in world."""
    if guess is None:
        _, rvec, tvec = cv2.solvePnP(points, uv, k, None, flags=cv2.SOLVEPNP_EPNP)
    else:
        rvec, tvec = (g.copy() for g in guess)
    _, rvec, tvec = cv2.solvePnP(
        points,
        uv,
        k,
        None,
        rvec,
        tvec,
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    rotation, _ = cv2.Rodrigues(rvec)
    return (rvec, tvec), -rotation.T @ tvec.ravel()


def largest_half_move(points, uv, depth, k, guess, centre):
    moves = []
    for key in (uv[:, 0], uv[:, 1], depth):
        for half in (key <= np.median(key), key > np.median(key)):
            if half.sum() < 6:
                return float("inf")
            _, c = fit(points[half], uv[half], k, guess)
            moves.append(float(np.linalg.norm(c - centre)))
    return max(moves)


def directions():
    for x in (-1, 0, 1):
        for y in (-1, 0, 1):
            for z in (-1, 0, 1):
                if (x, y, z) != (0, 0, 0):
                    v = np.array([x, y, z], float)
                    yield v / np.linalg.norm(v)


def share_explained_away(points, uv, k, centre):
    """The largest share of inliers within THRESHOLD_PX of a camera AWAY_M from `centre`."""
    bearings = (np.linalg.inv(k) @ np.c_[uv, np.ones(len(uv))].T).T
    bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
    best = 0.0
    for d in directions():
        moved = centre + AWAY_M * d
        towards = points - moved
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        # The rotation taking camera bearings to world directions (least squares, Kabsch).
        u, _, vt = np.linalg.svd(bearings.T @ towards)
        sign = np.sign(np.linalg.det(vt.T @ u.T))
        world_from_camera = vt.T @ np.diag([1, 1, sign]) @ u.T
        in_camera = (world_from_camera.T @ (points - moved).T).T
        ahead = in_camera[:, 2] > 0
        projected = (k @ in_camera.T).T
        projected = projected[:, :2] / projected[:, 2:3]
        within = np.linalg.norm(projected - uv, axis=1) < THRESHOLD_PX
        best = max(best, float(np.mean(within & ahead)))
    return best


def main(paths):
    for path in paths:
        with open(path) as f:
            rows = json.load(f)["queries"]
        for row in rows:
            inliers = (row.get("at_answer") or {}).get("inliers")
            if not inliers:
                continue
            fx, fy, cx, cy = row["intrinsics"]
            k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
            points = np.array([i["point_in_world"] for i in inliers], float)
            uv = np.array([i["uv"] for i in inliers], float)
            depth = np.array([i["depth_m"] for i in inliers])
            guess, centre = fit(points, uv, k)
            truth = np.array(row["world_from_camera_truth"])[:3, 3]
            wrong = row["refined"] and (row["error_m"] > 0.25 or row["error_deg"] > 5)
            print(
                f"{row['query']:14s} refined={row['refined']!s:5s} answered {row['error_m']:.3f} m"
                f"{' WRONG' if wrong else ''}  refit {np.linalg.norm(centre - truth):.3f} m  "
                f"inliers {len(inliers):4d}  depth {np.percentile(depth, 5):.1f}-"
                f"{np.percentile(depth, 95):.1f} m  largest half move "
                f"{largest_half_move(points, uv, depth, k, guess, centre):.3f} m  "
                f"explained {AWAY_M * 100:.0f} cm away {share_explained_away(points, uv, k, centre):.2f}"
            )


if __name__ == "__main__":
    main(sys.argv[1:])
