"""Inverse problems: fit scattering coefficients to target images with Optimistix.

    import fit, render
    scene = render.load_scene("examples/scenes/milk_sphere.toml")
    res = fit.fit_materials(scene, "photo.exr", ["milk"])
    print(res.summary())
    fit.write_fitted_toml("fitted.toml", res)
"""

from ._errors import FitError as FitError
from ._params import apply_params as apply_params, initial_params as initial_params
from ._residuals import FitArgs as FitArgs, model_images as model_images, residuals as residuals
from ._result import FitResult as FitResult, MaterialFit as MaterialFit, StageInfo as StageInfo
from ._lm import StepInfo as StepInfo
from ._solve import SOLVERS as SOLVERS, Stage as Stage, fit_materials as fit_materials, make_solver as make_solver
from ._targets import check_mask as check_mask, check_target as check_target, read_mask as read_mask, read_target as read_target
from ._toml import fitted_toml as fitted_toml, material_table as material_table, write_fitted_toml as write_fitted_toml
from ._report import loss_curve as loss_curve, side_by_side as side_by_side, write_report as write_report
from ._ladder import with_model as with_model
from ._nuisance import Nuisances as Nuisances, make_nuisances as make_nuisances
from ._coverage import object_coverage as object_coverage
