"""`glassmilk fit SCENE --target IMG --material NAME -o fitted.toml`: fit scattering
coefficients of translucent materials to target images (docs/fitting.md)."""

from __future__ import annotations

import os
import sys
import time

from . import common
from .common import UsageError


def register(sub) -> None:
    """Add ``glassmilk fit`` to the subcommand parsers."""
    p = sub.add_parser(
        "fit", help="fit sigma_a, sigma_s of translucent materials to target images",
        description="Fit the absorption and scattering coefficients (sigma_a, sigma_s per RGB channel, 1/mm) of "
                    "translucent materials so that renders of SCENE match the target images, by least squares "
                    "(Levenberg-Marquardt by default) on a deterministic render (fixed seed). Prints the fitted "
                    "coefficients with standard errors and writes them as [materials.NAME] tables.")
    p.add_argument("scene", help="scene file (TOML); its camera must match the targets' size")
    p.add_argument("--target", action="append", required=True, metavar="IMG",
                   help="target image (EXR linear, PNG/JPEG sRGB); repeat for several images of the scene")
    p.add_argument("--material", action="append", required=True, metavar="NAME",
                   help="translucent material to fit; repeat for several")
    p.add_argument("--mask", metavar="IMG", help="mask image (non-zero = use the pixel), applied to every target")
    p.add_argument("--solver", choices=("lm", "gn", "bfgs"), default="lm",
                   help="lm: Levenberg-Marquardt (default); gn: Gauss-Newton; bfgs: BFGS on a scalar (robust) loss")
    p.add_argument("--loss", choices=("l2", "huber", "cauchy"), default=None,
                   help="loss for --solver bfgs (default l2; huber and cauchy need bfgs)")
    p.add_argument("--loss-scale", type=float, default=0.1, help="scale of the robust loss, relative units (default 0.1)")
    p.add_argument("--exposure", "--fit-exposure", dest="exposure", action="store_true",
                   help="also fit one exposure scale per target")
    p.add_argument("--fit-white-balance", action="store_true",
                   help="also fit a white-balance gain per RGB channel (green held at 1 with --fit-exposure)")
    p.add_argument("--fit-light-scale", action="store_true",
                   help="also fit a radiance scale per light of the scene (the first light held at 1 with "
                        "--fit-exposure or --fit-white-balance; refused for a scene with one light then)")
    p.add_argument("--mask-object", action="store_true",
                   help="use only pixels wholly covered by the fitted materials' shapes (with --mask: both)")
    p.add_argument("--init", metavar="PRESET", help="start every fitted material from this preset (default: the scene's values)")
    p.add_argument("--schedule", metavar="K[:SPP[:SSS[:STEPS]]],...",
                   help="coarse-to-fine stages, e.g. 4:32,1 (1/4 resolution at 32 spp, then full resolution)")
    p.add_argument("--max-steps", type=int, default=100, help="solver steps per stage (default 100)")
    p.add_argument("--resample", type=int, default=2, metavar="N",
                   help="solve the last stage up to N more times with the BSSRDF sampling re-frozen at the solution "
                        "(default 2; 0: sampling stays frozen at the start)")
    p.add_argument("--rtol", type=float, default=1e-5, help="relative tolerance (default 1e-5)")
    p.add_argument("--atol", type=float, default=1e-6, help="absolute tolerance (default 1e-6)")
    g = p.add_argument_group("models, stopping and standard errors")
    g.add_argument("--models", metavar="MODEL[:SPP],...",
                   help="model ladder: fit with the first model, then polish with each next one from the solution "
                        "before (e.g. dipole,random_walk:256; :SPP sets that rung's camera samples per pixel); "
                        f"models: {', '.join(common.SSS_MODELS)}; or 'auto' alone: the cheapest adequate model per "
                        "material (as --sss-model auto, --sss-tolerance), then the model the rule demands at the "
                        "fitted coefficients. Default: the scene's model (or --sss-model). "
                        "The random walk has forward-mode derivatives only (needs --solver lm or gn)")
    g.add_argument("--noise-tol", metavar="X",
                   help="stop once a step changes the loss by less than X times the residual variance, i.e. moves "
                        "the solution by less than sqrt(2X) standard errors (default 0.02: 0.2 standard errors)")
    g.add_argument("--target-noise", metavar="X",
                   help="the target's per-pixel noise (standard deviation) as a fraction of its mean over the mask, "
                        "> 0 (default: estimated from the residual)")
    g.add_argument("--jacobian-keys", metavar="N",
                   help="other keys at which the residuals and Jacobian are evaluated at the solution, so that the "
                        "standard errors include the fit's own render noise (default 4; 0: the fixed-key formula)")
    g.add_argument("--undetermined", metavar="X",
                   help="relative standard error above which a direction of the log-parameters is reported "
                        "undetermined (default 0.3 = 30%%)")
    g = p.add_argument_group("sampling and time budget (docs/fitting.md, \"The fitter chooses its sampling\")")
    g.add_argument("--budget", metavar="SECONDS",
                   help="wall time for the whole fit, compilation included (> 0): caps the chosen samples, the steps "
                        "and the re-freezing rounds (default 600 when the fitter chooses the sampling, else none)")
    g.add_argument("--render-noise", metavar="X",
                   help="the fitter raises spp per stage until the render's noise per residual is X times the "
                        "target's in the last stage (default 0.5); it chooses the sampling unless --spp, "
                        "--sss-samples, a --schedule stage's SPP/SSS or a --models rung's :SPP is given")
    p.add_argument("-o", "--output", required=True, help="fitted materials as TOML ([materials.NAME] tables)")
    p.add_argument("--report", metavar="DIR", help="write side_by_side.png, loss.png, summary.json/.txt, fit_T.exr here")
    p.add_argument("-q", "--quiet", action="store_true", help="no per-step progress")
    common.add_overrides(p)
    p.set_defaults(func=cmd_fit)


def cmd_fit(args) -> int:
    common.check_flags(args)
    if not args.output.lower().endswith(".toml"):
        raise UsageError(f"-o {args.output}: the fitted materials are written as TOML; use a .toml file name")
    if os.path.isdir(args.output):
        raise UsageError(f"-o {args.output}: is a directory; give a file name, e.g. {os.path.join(args.output, 'fitted.toml')}")
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        raise UsageError(f"-o {args.output}: directory {out_dir} does not exist")
    if args.report and os.path.exists(args.report) and not os.path.isdir(args.report):
        raise UsageError(f"--report {args.report}: exists and is not a directory")
    if args.max_steps < 1:
        raise UsageError(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.resample < 0:
        raise UsageError(f"--resample must be >= 0, got {args.resample}")
    loss = args.loss or "l2"
    if loss != "l2" and args.solver != "bfgs":
        raise UsageError(f"--loss {loss} needs --solver bfgs")
    keywords = fitter_keywords(args)
    checked = common.check_scene(args)
    _check_photo_inputs(args, checked.width, checked.height)
    plots = bool(args.report) and common.have_matplotlib()
    common.setup_jax(args)
    from fit import Stage, fit_materials, write_fitted_toml, write_report

    schedule = [Stage.parse(s.strip()) for s in args.schedule.split(",")] if args.schedule else None
    scene = common.load(args)

    def on_step(info):  # LM / GN: loss, the loss it is compared with, step norm, damping, verdict
        if not args.quiet:
            print(f"  {info.line()}", file=sys.stderr)

    def progress(step, trial, current):  # BFGS (LM / GN report through on_step)
        if not args.quiet and args.solver == "bfgs":
            print(f"  step {step}: loss {trial:.6g} (from {current:.6g})", file=sys.stderr)

    if not args.quiet:
        print(f"fitting {', '.join(args.material)} of {args.scene} to {len(args.target)} target(s) with {args.solver}",
              file=sys.stderr)
    t0 = time.perf_counter()
    res = fit_materials(scene, args.target, args.material, mask=args.mask, fit_exposure=args.exposure,
                        solver=args.solver, loss=loss, loss_scale=args.loss_scale, init=args.init,
                        schedule=schedule, max_steps=args.max_steps, rtol=args.rtol, atol=args.atol,
                        on_step=on_step, progress=progress, resample=args.resample,
                        fit_white_balance=args.fit_white_balance, fit_light_scale=args.fit_light_scale,
                        mask_object=args.mask_object, **keywords)
    elapsed = time.perf_counter() - t0
    print(res.summary())
    common.check_interrupted()
    write_fitted_toml(args.output, res, source=args.scene)
    print(f"wrote {args.output}")
    if args.report:
        inputs = dict(scene=args.scene, targets=args.target, materials=args.material, mask=args.mask,
                      solver=args.solver, loss=loss, exposure=args.exposure, init=args.init, schedule=args.schedule,
                      white_balance=args.fit_white_balance, light_scale=args.fit_light_scale,
                      mask_object=args.mask_object,
                      resample=args.resample, **{k: v for k, v in keywords.items()},
                      spp=scene.settings.spp, sss_samples=scene.settings.sss_samples, seed=scene.settings.seed)
        for p in write_report(args.report, res, inputs=inputs, plots=plots):
            print(f"wrote {p}")
    print(f"fit took {elapsed:.1f} s")
    if not res.success:
        print(f"glassmilk fit: warning: the solver did not converge: {res.result}", file=sys.stderr)
    if args.report and not plots:
        raise UsageError(f"--report {args.report}: the plots (side_by_side.png, loss.png) need matplotlib, which "
                         f"is not installed (pip install matplotlib); the fit and the text report were written")
    return 0


def _number(flag: str, text: str | None, *, integer: bool = False, positive: bool = False):
    """The value of a numeric flag, or UsageError naming the flag (plain Python)."""
    if text is None:
        return None
    what = "an integer" if integer else "a number"
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise UsageError(f"{flag} must be {what}, got {text!r}") from None
    if not integer and not (value == value and abs(value) != float("inf")):
        raise UsageError(f"{flag} must be a finite number, got {text!r}")
    if positive and not value > 0:
        raise UsageError(f"{flag} must be > 0, got {text}")
    if not positive and value < 0:
        raise UsageError(f"{flag} must be >= 0, got {text}")
    return value


def parse_models(text: str) -> list[str]:
    """``--models dipole,random_walk:256`` as the list `fit.fit_materials(models=...)` takes,
    checked in plain Python (the names are `common.SSS_MODELS`)."""
    items = [t.strip() for t in text.split(",")]
    for item in items:
        name, sep, spp = item.partition(":")
        if name not in common.SSS_MODEL_CHOICES:
            raise UsageError(f"--models {text}: unknown model {name!r}; expected MODEL[:SPP],... with MODEL one of "
                             f"{', '.join(common.SSS_MODEL_CHOICES)}")
        if name == "auto" and len(items) > 1:
            raise UsageError(f"--models {text}: 'auto' is a ladder by itself (the chosen models, then the model the "
                             f"rule demands at the fitted coefficients): give --models auto alone")
        if sep and not (spp.isdigit() and int(spp) >= 1):
            raise UsageError(f"--models {text}: {item!r}: the samples per pixel after ':' must be an integer >= 1")
    return items


def fitter_keywords(args) -> dict:
    """The keywords of `fit.fit_materials` given by --models, --noise-tol, --target-noise,
    --jacobian-keys and --undetermined (only those given), checked before JAX starts."""
    out = {}
    if args.models is not None:
        if args.sss_model is not None:
            raise UsageError("give --models or --sss-model, not both (--models MODEL fits with that one model)")
        out["models"] = parse_models(args.models)
        if out["models"][0].partition(":")[0] == "auto":
            args.sss_model = "auto"  # the scene is loaded with the rule's choices (and --sss-tolerance)
    models = out.get("models", [args.sss_model] if args.sss_model else [])
    if args.solver == "bfgs" and any(m.partition(":")[0] == "random_walk" for m in models):
        raise UsageError("--solver bfgs needs reverse-mode gradients, which the random walk (a while_loop) does not "
                         "have: use --solver lm or gn")
    for flag, key, integer, positive in (("--noise-tol", "noise_tol", False, False),
                                         ("--target-noise", "target_noise", False, True),
                                         ("--jacobian-keys", "jacobian_keys", True, False),
                                         ("--undetermined", "undetermined", False, True)):
        value = _number(flag, getattr(args, key), integer=integer, positive=positive)
        if value is not None:
            out[key] = value
    out["sampling"], why = sampling_mode(args)
    for flag, key in (("--budget", "budget"), ("--render-noise", "render_noise")):
        value = _number(flag, getattr(args, key, None), positive=True)
        if value is not None:
            out[key] = value
    if out["sampling"] == "scene" and "render_noise" in out:
        raise UsageError(f"--render-noise sets the goal of the sampling the fitter chooses, but {why} sets it: "
                         f"give one of the two")
    return out


def sampling_mode(args) -> tuple[str, str]:
    """("auto", "") when the fit's samples are not set on the command line, else
    ("scene", the flag that sets them)."""
    if getattr(args, "spp", None) is not None:
        return "scene", "--spp"
    if getattr(args, "sss_samples", None) is not None:
        return "scene", "--sss-samples"
    for st in (args.schedule or "").split(","):
        parts = st.strip().split(":")
        if len(parts) >= 2 and any(p.strip() for p in parts[1:3]):
            return "scene", f"--schedule stage {st.strip()!r}"
    for m in (args.models or "").split(","):
        if ":" in m:
            return "scene", f"--models rung {m.strip()!r}"
    return "auto", ""
def _image_size(path: str, flag: str) -> tuple[int, int]:
    """(width, height) of an image file, read from its header (no JAX)."""
    import OpenImageIO as oiio

    if not os.path.isfile(path):
        raise UsageError(f"{flag} {path}: file not found")
    inp = oiio.ImageInput.open(path)
    if inp is None:
        msg = oiio.geterror().strip() or "unknown format"
        raise UsageError(f"{flag} {path}: not an image OpenImageIO can read ({msg}); expected EXR, HDR, PNG or JPEG")
    try:
        spec = inp.spec()
        return int(spec.width), int(spec.height)
    finally:
        inp.close()


def _check_photo_inputs(args, width: int, height: int) -> None:
    """Targets and mask of the camera's size, a mask that selects something, and light
    scales that can be determined: checked in plain Python before JAX starts."""
    for path in args.target:
        w, h = _image_size(path, "--target")
        if (w, h) != (width, height):
            raise UsageError(f"--target {path}: the image is {w}x{h} pixels but the scene camera renders "
                             f"{width}x{height} (width x height); resize the image or give --resolution {w}x{h}")
    if args.mask:
        w, h = _image_size(args.mask, "--mask")
        if (w, h) != (width, height):
            raise UsageError(f"--mask {args.mask}: the mask is {w}x{h} pixels but the scene camera renders "
                             f"{width}x{height} (width x height); expected a mask of the targets' size")
        import numpy as np

        import render

        m = render.read_image(args.mask)
        if not np.all(np.isfinite(m)):
            raise UsageError(f"--mask {args.mask}: the mask has NaN or infinite values; expected 0 (ignore) or "
                             f"non-zero (use) per pixel")
        if not np.any(m != 0):
            raise UsageError(f"--mask {args.mask}: the mask selects no pixel (every pixel is zero); expected "
                             f"non-zero where the object is")
    if args.fit_light_scale:
        import tomllib

        with open(args.scene, "rb") as f:
            lights = tomllib.load(f).get("lights", [])
        n = len(lights) if isinstance(lights, list) else 0
        if n == 0:
            raise UsageError(f"--fit-light-scale: {args.scene} has no light to scale")
        if n == 1 and (args.exposure or args.fit_white_balance):
            other = "--fit-exposure" if args.exposure else "--fit-white-balance"
            raise UsageError(f"--fit-light-scale with {other}: {args.scene} has one light, whose scale is exactly "
                             f"the {'exposure' if args.exposure else 'white-balance gains'}; give one of the two "
                             f"flags, or a scene with two or more lights")
