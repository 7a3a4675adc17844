#!/usr/bin/env python3
"""shellmarch CPU path against VTK's unstructured-grid volume mappers, side by side in one run.

Renders one scene (camera + transfer function) with
  * shellmarch `volume` at the default dt, and `exact`           (CPU backend, RAYON_NUM_THREADS)
  * vtkUnstructuredGridVolumeRayCastMapper                      (on the tetrahedralized mesh)
  * vtkProjectedTetrahedraMapper (OpenGL, ParaView's default)   (on the tetrahedralized mesh)
and compares each against a converged reference: shellmarch `volume` at dt = default/16 with
early termination off.

What is compared: premultiplied RGB over a black background, in the transfer function's own
colour space (the "linear" RGB of the control points, no gamma applied to anyone). shellmarch's EXR
is exactly that; VTK writes the transfer function's RGB values straight into the framebuffer
and composites over the black background, so its framebuffer holds the same quantity (8 bits per
channel: VTK's ray cast mapper builds an unsigned-char image, the projected-tets mapper blits its
float FBO into the 8-bit window). PSNR with peak 1.0 over all pixels and the three channels.

Usage: see README.md beside this file.
"""
import argparse
import csv
import json
import math
import os
import resource
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))

# The speed-error bench's scene (crates/render/benches/speed_error.rs), field range pinned.
EYE = [16.0, -16.0, 9.0]
TARGET = [1.5, 0.0, 0.0]
UP = [0.0, 0.0, 1.0]
FOVY = 40.0
TF_POINTS = [[0.0, 0.1, 0.2, 0.9, 0.0], [0.3, 0.1, 0.3, 0.9, 0.02],
             [0.6, 0.9, 0.9, 0.9, 0.1], [1.0, 0.8, 0.05, 0.02, 0.6]]
UNIT_DISTANCE = 0.5
FIELD = "pressure"


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def scene_toml(mesh, size, rng, mode, step=None, early=None):
    s = f'[mesh]\npath = "{mesh}"\nfield = "{FIELD}"\n'
    s += f"[camera]\neye = {EYE}\ntarget = {TARGET}\nup = {UP}\nfovy_deg = {FOVY}\n"
    s += f"width = {size}\nheight = {size}\n"
    s += f"[transfer_function]\nrange = [{rng[0]!r}, {rng[1]!r}]\npoints = {TF_POINTS}\n"
    s += f"unit_distance = {UNIT_DISTANCE}\n"
    s += f'[render]\nmode = "{mode}"\nbackend = "cpu"\nbackground = [0.0, 0.0, 0.0, 1.0]\n'
    if step is not None:
        s += f"step = {step!r}\n"
    if early is not None:
        s += f"early_termination = {early!r}\n"
    return s


def read_exr_rgb(path):
    import OpenEXR
    px = OpenEXR.File(path).parts[0].channels["RGBA"].pixels
    return np.asarray(px[..., :3], dtype=np.float64)  # premultiplied = over black; row 0 = top


def psnr(img, ref):
    mse = float(np.mean((img - ref) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


def run_shellmarch(binary, out, name, toml, frames, threads, cpu_frames=True):
    sp = os.path.join(out, f"scene_{name}.toml")
    with open(sp, "w") as f:
        f.write(toml)
    exr = os.path.join(out, f"{name}.exr")
    rep = os.path.join(out, f"{name}.json")
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    cmd = [binary, "render", sp, "-o", exr, "--report", rep, "--frames", str(frames)]
    log("+", " ".join(cmd))
    def child_cpu():
        u = resource.getrusage(resource.RUSAGE_CHILDREN)
        return u.ru_utime + u.ru_stime
    t0, c0 = time.perf_counter(), child_cpu()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall, cpu = time.perf_counter() - t0, child_cpu() - c0
    r = json.load(open(rep))
    ft = r["frame_times_s"]
    out = dict(img=read_exr_rgb(exr), frames=ft[1:] if len(ft) > 1 else ft, warmup=ft[0],
               step=r.get("step"), wall=wall, report=r, cpu_total=cpu)
    if frames > 0 and cpu_frames:
        # CPU seconds per frame (both threads added up), load-robust: the same run with
        # --frames 0 gives load + setup + warm-up; the difference / frames is per frame.
        cmd0 = [binary, "render", sp, "--report", rep + ".0.json", "--frames", "0"]
        c1 = child_cpu()
        subprocess.run(cmd0, check=True, env=env, stdout=subprocess.DEVNULL)
        out["cpu_frames"] = [max(0.0, cpu - (child_cpu() - c1)) / frames] * frames
    return out


def loadavg():
    return "%.2f %.2f %.2f" % os.getloadavg()


def vtk_setup(threads):
    import vtk
    vtk.vtkSMPTools.SetBackend("STDThread")
    vtk.vtkSMPTools.Initialize(threads)
    vtk.vtkMultiThreader.SetGlobalMaximumNumberOfThreads(threads)
    return vtk


def vtk_render(vtk, grid, rng, size, which, frames, threads, integrator=None):
    ctf = vtk.vtkColorTransferFunction()
    ctf.SetColorSpaceToRGB()
    otf = vtk.vtkPiecewiseFunction()
    for s, r, g, b, a in TF_POINTS:
        x = rng[0] + s * (rng[1] - rng[0])
        ctf.AddRGBPoint(x, r, g, b)
        otf.AddPoint(x, a)
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(UNIT_DISTANCE)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()

    if which == "raycast":
        mapper = vtk.vtkUnstructuredGridVolumeRayCastMapper()
        mapper.SetNumberOfThreads(threads)
        mapper.AutoAdjustSampleDistancesOff()
        mapper.SetImageSampleDistance(1.0)
        if integrator == "linear":
            mapper.SetRayIntegrator(vtk.vtkUnstructuredGridLinearRayIntegrator())
        elif integrator == "partial":
            mapper.SetRayIntegrator(vtk.vtkUnstructuredGridPartialPreIntegration())
        elif integrator == "preint":
            mapper.SetRayIntegrator(vtk.vtkUnstructuredGridPreIntegration())
    else:
        mapper = vtk.vtkProjectedTetrahedraMapper()  # the OpenGL override via the factory
    mapper.SetInputData(grid)
    mapper.SetScalarModeToUsePointFieldData()
    mapper.SelectScalarArray(FIELD)
    vol = vtk.vtkVolume()
    vol.SetMapper(mapper)
    vol.SetProperty(prop)

    ren = vtk.vtkRenderer()
    ren.SetBackground(0, 0, 0)
    ren.AddVolume(vol)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.SetMultiSamples(0)
    win.AddRenderer(ren)
    win.SetSize(size, size)
    cam = ren.GetActiveCamera()
    cam.SetPosition(*EYE)
    cam.SetFocalPoint(*TARGET)
    cam.SetViewUp(*UP)
    cam.SetViewAngle(FOVY)  # vertical (UseHorizontalViewAngle is off)
    ren.ResetCameraClippingRange()

    times, cpus = [], []
    for k in range(frames + 1):
        cam.Modified()  # force a full re-render (no cached image)
        vol.Modified()
        t0, c0 = time.perf_counter(), time.process_time()
        win.Render()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        log(f"  vtk {which} frame {k}: {times[-1]:.3f} s (load {loadavg()})")

    w2i = vtk.vtkWindowToImageFilter()
    w2i.SetInput(win)
    w2i.SetInputBufferTypeToRGB()
    w2i.ReadFrontBufferOff()
    w2i.Update()
    from vtk.util.numpy_support import vtk_to_numpy
    im = w2i.GetOutput()
    arr = vtk_to_numpy(im.GetPointData().GetScalars()).reshape(size, size, 3)
    img = arr[::-1].astype(np.float64) / 255.0  # VTK's row 0 is the bottom
    name = mapper.GetClassName()
    win.Finalize()
    return dict(img=img, frames=times[1:], warmup=times[0], cls=name, cpu_frames=cpus[1:])


def save_png(img, path, tile=None):
    """Display PNG: the compared quantity (premultiplied RGB over black), sRGB-encoded; each
    square tile shrunk to `tile` px (keeps the committed PNGs small)."""
    from PIL import Image
    x = np.clip(img, 0, 1)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    im = Image.fromarray((x * 255 + 0.5).astype(np.uint8))
    h = img.shape[0]
    if tile and tile < h:
        im = im.resize((img.shape[1] * tile // h, tile), Image.LANCZOS)
    im.save(path, optimize=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", required=True, help=".vtu (single piece, mixed elements)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--frames", type=int, default=3, help="timed frames after one warm-up")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shellmarch", default=os.path.join(HERE, "..", "..", "target", "release", "shellmarch"))
    ap.add_argument("--work", default="/tmp/vtkcmp/work", help="scratch dir (EXRs, scenes, reports)")
    ap.add_argument("--out", default=HERE, help="where results.csv and PNGs go")
    ap.add_argument("--tag", default="", help="suffix for result files")
    ap.add_argument("--skip", default="", help="comma list of: raycast,pt,exact")
    ap.add_argument("--integrators", default="default,linear",
                    help="ray-cast integrators to run: default (the mapper's own choice), linear, partial, preint")
    ap.add_argument("--order", default="shellmarch-first", choices=["shellmarch-first", "vtk-first"],
                    help="which side is timed first (run both to see the effect of changing load)")
    ap.add_argument("--dt-multiples", default="4",
                    help="extra shellmarch volume runs at these multiples of the default dt (coarser = faster)")
    ap.add_argument("--ref-div", type=int, default=16, help="reference dt = default/N")
    a = ap.parse_args()
    skip = set(x for x in a.skip.split(",") if x)
    os.makedirs(a.work, exist_ok=True)
    os.makedirs(a.out, exist_ok=True)
    mesh = os.path.abspath(a.mesh)
    tag = a.tag or f"{a.size}_{a.order}"
    rows, imgs = [], {}
    load_samples = [os.getloadavg()[0]]

    vtk = vtk_setup(a.threads)
    log(f"VTK {vtk.vtkVersion.GetVTKVersion()}, SMP backend {vtk.vtkSMPTools.GetBackend()}, "
        f"threads {vtk.vtkSMPTools.GetEstimatedNumberOfThreads()}; load {loadavg()}")

    # --- VTK input: read, tetrahedralize (timed separately) ---
    t0 = time.perf_counter()
    rd = vtk.vtkXMLUnstructuredGridReader()
    rd.SetFileName(mesh)
    rd.Update()
    grid0 = rd.GetOutput()
    t_read = time.perf_counter() - t0
    n_cells = grid0.GetNumberOfCells()
    rng = grid0.GetPointData().GetArray(FIELD).GetRange()
    t0 = time.perf_counter()
    tf = vtk.vtkDataSetTriangleFilter()
    tf.TetrahedraOnlyOn()
    tf.SetInputData(grid0)
    tf.Update()
    tets = tf.GetOutput()
    t_tet = time.perf_counter() - t0
    n_tets = tets.GetNumberOfCells()
    tets.GetPointData().SetActiveScalars(FIELD)
    log(f"mesh {n_cells} cells -> {n_tets} tets in {t_tet:.2f} s (read {t_read:.2f} s); range {rng}")

    # --- shellmarch: default volume, exact, reference ---
    sm_vol = run_shellmarch(a.shellmarch, a.work, "sm_volume", scene_toml(mesh, a.size, rng, "volume"),
                            a.frames, a.threads)
    load_samples.append(os.getloadavg()[0])
    dt = sm_vol["step"]
    ref = run_shellmarch(a.shellmarch, a.work, "sm_reference",
                         scene_toml(mesh, a.size, rng, "volume", step=dt / a.ref_div, early=1.0), 0, a.threads,
                         cpu_frames=False)
    load_samples.append(os.getloadavg()[0])
    R = ref["img"]
    imgs["reference"] = R

    def add(name, renderer, r, prep=""):
        ft = r["frames"]
        rows.append(dict(
            variant=name, renderer=renderer, elements=n_cells, tets=n_tets, size=f"{a.size}x{a.size}",
            prep=prep, warmup_s=f"{r['warmup']:.3f}", frame_s=f"{float(np.mean(ft)):.3f}",
            frame_min_s=f"{min(ft):.3f}", frames=" ".join(f"{x:.3f}" for x in ft),
            cpu_s_per_frame=f"{float(np.mean(r['cpu_frames'])):.3f}" if r.get("cpu_frames") else "",
            psnr_db=f"{psnr(r['img'], R):.2f}",
            psnr8_db=f"{psnr(np.round(r['img'] * 255) / 255, R):.2f}",
            load1=f"{os.getloadavg()[0]:.2f}"))
        imgs[name] = r["img"]
        log(f"{name}: frame {rows[-1]['frame_s']} s, PSNR {rows[-1]['psnr_db']} dB")

    def shellmarch_rows():
        if a.order == "vtk-first":  # re-time the default volume after VTK ran
            sm = run_shellmarch(a.shellmarch, a.work, "sm_volume", scene_toml(mesh, a.size, rng, "volume"),
                                a.frames, a.threads)
        else:
            sm = sm_vol
        add("shellmarch volume (default dt)", f"shellmarch CPU, dt={dt:.4g}", sm)
        for m in [float(x) for x in a.dt_multiples.split(",") if x]:
            r = run_shellmarch(a.shellmarch, a.work, f"sm_volume_x{m:g}",
                               scene_toml(mesh, a.size, rng, "volume", step=dt * m), a.frames, a.threads)
            add(f"shellmarch volume (dt = {m:g} x default)", f"shellmarch CPU, dt={dt * m:.4g}", r)
        if "exact" not in skip:
            sm_ex = run_shellmarch(a.shellmarch, a.work, "sm_exact", scene_toml(mesh, a.size, rng, "exact"),
                                   a.frames, a.threads)
            add("shellmarch exact", "shellmarch CPU", sm_ex)
            load_samples.append(os.getloadavg()[0])

    def vtk_rows():
        if "raycast" not in skip:
            for integ in [x for x in a.integrators.split(",") if x]:
                rc = vtk_render(vtk, tets, rng, a.size, "raycast", a.frames, a.threads, integ)
                name = "VTK ray cast" if integ == "default" else f"VTK ray cast ({integ} integrator)"
                add(name, rc["cls"], rc, prep=f"tetrahedralize {t_tet:.2f} s")
                load_samples.append(os.getloadavg()[0])
        if "pt" not in skip:
            pt = vtk_render(vtk, tets, rng, a.size, "pt", a.frames, a.threads)
            add("VTK projected tetrahedra", pt["cls"] + " (llvmpipe)", pt, prep=f"tetrahedralize {t_tet:.2f} s")
            load_samples.append(os.getloadavg()[0])

    if a.order == "shellmarch-first":
        shellmarch_rows()
    vtk_rows()
    if a.order == "vtk-first":
        shellmarch_rows()

    # --- outputs ---  (rows are in run order)
    csv_path = os.path.join(a.out, f"results_{tag}.csv")
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    meta = dict(vtk=vtk.vtkVersion.GetVTKVersion(), python=sys.version.split()[0],
                reference=f"shellmarch volume dt={dt / a.ref_div:.4g} (default/{a.ref_div}), early_termination=1.0",
                reference_frame_s=ref["warmup"], read_s=t_read, tetrahedralize_s=t_tet,
                load1_samples=load_samples, nproc=os.cpu_count(), threads=a.threads,
                lp_num_threads=os.environ.get("LP_NUM_THREADS"), order=a.order,
                mesh=mesh, size=a.size, frames=a.frames)
    json.dump(meta, open(os.path.join(a.out, f"meta_{tag}.json"), "w"), indent=1)

    # side-by-side strip (reference first), and one PNG per renderer
    order = ["reference"] + sorted((r["variant"] for r in rows), key=lambda v: (not v.startswith("shellmarch"), v))
    strip = np.concatenate([imgs[k] for k in order], axis=1)
    save_png(strip, os.path.join(a.out, f"side_by_side_{tag}.png"), tile=256)
    diffs = np.concatenate([np.abs(imgs[k] - R) * 8 for k in order], axis=1)
    save_png(diffs, os.path.join(a.out, f"diff_x8_{tag}.png"), tile=256)

    print(f"| variant | renderer | frame s (mean of {a.frames} after warm-up) | CPU s/frame | warm-up s | prep | PSNR dB | PSNR dB (8-bit) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['renderer']} | {r['frame_s']} ({r['frames']}) | {r['cpu_s_per_frame']} | {r['warmup_s']} | "
              f"{r['prep'] or '–'} | {r['psnr_db']} | {r['psnr8_db']} |")
    print(json.dumps(meta, indent=1))
    by = {r["variant"]: r for r in rows}
    sv = by["shellmarch volume (default dt)"]
    for k in ("VTK ray cast", "VTK projected tetrahedra"):
        if k in by:
            sp = float(by[k]["frame_s"]) / float(sv["frame_s"])
            print(f"shellmarch volume vs {k}: {sp:.1f}x faster, PSNR {sv['psnr_db']} vs {by[k]['psnr_db']} dB")


if __name__ == "__main__":
    main()
