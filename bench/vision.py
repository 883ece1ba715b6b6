"""``trirod bench vision``: model rendering, distance maps, projections, twin synthesis.

The estimator's per-camera rendering path is: project the rod tubes (silhouette edges
through the full camera model) and compute the distance map of eq. (2) in the rods' region
of interest. Two flavours are timed: the exact band map (:func:`tube_distance_map`, capped
at 32 px, the estimator's) and the raster path (binary mask + cv2.distanceTransform on the
same ROI). Target: at most 10 ms per camera at 2560 x 1920 on 2 cores.

The twin (``twin``): an image pair of the true robot at 2560 x 1920 from a solved
equilibrium, by the fast path and by the reference path (``reference=True``), timed
alternately in the same run so both see the same load; target 50 ms per pair. Wall-clock
medians and p95, the process CPU time per pair (all threads) and the load average at the
start and the end say how busy the machine was. The fast pair is formed in the calling
thread (the default) and, alternately, with ``parallel=True`` over all Numba threads, and
``still_scene_pair``: the pair of a scene that stands still, its mean images kept
(``twin_expected_images`` once, then ``expose_expected`` per frame: the same images, noise
and quantisation only; what the simulated robot's cameras do while the robot holds).
``preview``: the same pair at the dashboard's preview width (480 px), with one Numba
thread as in its preview process and with all threads; target 10 ms.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.common import machine_info, summary, time_calls


def run(args: argparse.Namespace) -> dict:
    from model import DEFAULT_CONFIG, solve
    from model.imaging.camera import default_cameras
    from model.imaging.render import (
        distance_map,
        project_centrelines,
        project_tubes,
        render_labels,
        render_mask,
        scene_from_equilibrium,
        scene_roi,
        tube_distance_map,
    )
    quick = bool(getattr(args, "quick", False))
    seed = int(getattr(args, "seed", 0))
    reps = 5 if quick else 40
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.0, np.radians(60.0), 3)
    eq = solve(DEFAULT_CONFIG, q).require_converged()
    scene = scene_from_equilibrium(eq)
    result: dict = {
        "benchmark": "vision",
        "machine": machine_info(),
        "q_rad": q.tolist(),
        "rod_points_per_rod": int(scene.rods.shape[1]),
        "target_per_camera_s": 0.010,
    }
    for label, scale in (("full_2560x1920", 1.0), ("half_1280x960", 0.5)):
        cams = [c.scaled(scale) if scale != 1 else c for c in default_cameras()]
        rois = [scene_roi(c, scene, margin=40 * scale) for c in cams]
        cap = 32.0 * scale

        def estimator_path():
            for c, r in zip(cams, rois):
                tp = project_tubes(c, scene.rods, scene.rod_diameter)
                tube_distance_map(c, scene, roi=r, max_distance=cap, projection=tp)

        def raster_path():
            for c, r in zip(cams, rois):
                distance_map(render_mask(c, scene, roi=r), roi=None)

        def projection():
            for c in cams:
                project_tubes(c, scene.rods, scene.rod_diameter)

        def centrelines():
            for c in cams:
                project_centrelines(c, scene)

        def masks():
            for c, r in zip(cams, rois):
                render_mask(c, scene, roi=r)

        def labels():
            for c in cams:
                render_labels(c, scene)

        entry = {
            "cameras": len(cams),
            "roi_pixels": [int((r[2] - r[0]) * (r[3] - r[1])) for r in rois],
            "distance_cap_px": cap,
            "estimator_path_both_cameras": summary(time_calls(estimator_path, repeats=reps, warmup=2)),
            "raster_mask_plus_cv2_distance_both_cameras": summary(time_calls(raster_path, repeats=max(3, reps // 4))),
            "tube_projection_both_cameras": summary(time_calls(projection, repeats=reps)),
            "centrelines_with_visibility_both_cameras": summary(time_calls(centrelines, repeats=reps)),
            "rod_mask_roi_both_cameras": summary(time_calls(masks, repeats=reps)),
            "label_image_all_parts_both_cameras": summary(time_calls(labels, repeats=max(3, reps // 4))),
        }
        entry["estimator_path_per_camera_median_s"] = entry["estimator_path_both_cameras"]["median_s"] / len(cams)
        entry["meets_target"] = entry["estimator_path_per_camera_median_s"] <= 0.010
        result[label] = entry
    # twin synthesis (true robot, two 2560 x 1920 cameras): fast and reference paths, alternately
    result["twin"] = _twin_figures(seed, q, quick)
    return result


def _timed(fn) -> tuple[float, float]:
    """(wall, process CPU) seconds of one call."""
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def _twin_figures(seed: int, q: np.ndarray, quick: bool) -> dict:
    import os

    import numba

    from model.imaging.camera import default_cameras
    from model.imaging.twin import expose_expected, make_twin, twin_equilibrium, twin_expected_images, twin_images

    load_start = os.getloadavg()
    t0 = time.perf_counter()
    twin = make_twin(seed)
    make_s = time.perf_counter() - t0
    teq = twin_equilibrium(twin, q)
    noise = np.random.default_rng(seed + 1)
    for _ in range(2):  # compile / load the kernels, warm the caches
        twin_images(twin, q, equilibrium=teq, rng=noise)
    twin_images(twin, q, equilibrium=teq, rng=noise, reference=True)
    n_ref = 3 if quick else 15
    per_ref = 2 if quick else 4  # fast pairs timed between two reference pairs
    twin_images(twin, q, equilibrium=teq, rng=noise, parallel=True)
    means = twin_expected_images(twin, q, equilibrium=teq)
    expose_expected(twin, means, noise)
    fast, fast_cpu, ref, ref_cpu, par, par_cpu, still, still_cpu = [], [], [], [], [], [], [], []
    for _ in range(n_ref):
        w, c = _timed(lambda: twin_images(twin, q, equilibrium=teq, rng=noise, reference=True))
        ref.append(w)
        ref_cpu.append(c)
        for _ in range(per_ref):
            w, c = _timed(lambda: twin_images(twin, q, equilibrium=teq, rng=noise))
            fast.append(w)
            fast_cpu.append(c)
            w, c = _timed(lambda: twin_images(twin, q, equilibrium=teq, rng=noise, parallel=True))
            par.append(w)
            par_cpu.append(c)
            w, c = _timed(lambda: expose_expected(twin, means, noise))
            still.append(w)
            still_cpu.append(c)
    with_solve = time_calls(lambda: twin_images(twin, q, rng=noise), repeats=2 if quick else 6)
    out = {
        "numba_threads": numba.get_num_threads(),
        "make_twin_s": make_s,
        "image_size": [twin.cameras[0].width, twin.cameras[0].height],
        "cameras": len(twin.cameras),
        "target_pair_s": 0.050,
        "image_pair_from_equilibrium": summary(fast),
        "image_pair_from_equilibrium_cpu_s_median": float(np.median(fast_cpu)),
        "image_pair_from_equilibrium_parallel": summary(par),
        "image_pair_from_equilibrium_parallel_cpu_s_median": float(np.median(par_cpu)),
        "reference_image_pair_from_equilibrium": summary(ref),
        "reference_image_pair_from_equilibrium_cpu_s_median": float(np.median(ref_cpu)),
        "speedup_median": float(np.median(ref) / np.median(fast)),
        "still_scene_pair": summary(still),
        "still_scene_pair_cpu_s_median": float(np.median(still_cpu)),
        "still_scene_means_s": summary(time_calls(lambda: twin_expected_images(twin, q, equilibrium=teq),
                                                  repeats=2 if quick else 6)),
        "image_pair_with_solve": summary(with_solve),
    }
    out["meets_target"] = out["image_pair_from_equilibrium"]["median_s"] <= 0.050
    # the dashboard's preview: the same seed's twin with cameras scaled to the width
    width = 480
    cams = default_cameras()
    ptwin = make_twin(seed, nominal_cameras=[c.scaled(width / cams[0].width) for c in cams])
    peq = twin_equilibrium(ptwin, q)
    preview = {"width": width, "size": [ptwin.cameras[0].width, ptwin.cameras[0].height], "target_pair_s": 0.010}
    threads = numba.get_num_threads()
    for label, n in (("one_thread", 1), ("all_threads", threads)):
        numba.set_num_threads(n)
        try:
            twin_images(ptwin, q, equilibrium=peq, rng=noise)
            preview[label] = summary(
                time_calls(lambda: twin_images(ptwin, q, equilibrium=peq, rng=noise), repeats=10 if quick else 60)
            )
        finally:
            numba.set_num_threads(threads)
    preview["meets_target"] = preview["one_thread"]["median_s"] <= 0.010
    out["preview"] = preview
    out["load_average_start"] = list(load_start)
    out["load_average_end"] = list(os.getloadavg())
    return out
