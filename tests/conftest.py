import itertools
import os

# the command line, run in-process by tests, must not turn this process over to the
# user's persistent compilation cache (tests of the cache run subprocesses with their own)
os.environ.setdefault("GLASSMILK_NO_CACHE", "1")
# Every program of the test processes, the ones nested in jax.grad / jvp and the tests' own
# jits included, compiles with the options the render's top-level jit uses on the CPU
# (render._integrator.COMPILER_OPTIONS: XLA's elemental fusion emitters, LLVM's optimisation
# level 1, YNNPACK for dots and convolutions only). The default run took 15.3 min with the
# emitters against 21.1 without, in two clean-clone runs. Float64 values move by about an ulp with them; the
# float64 finite-difference checks bound their own rounding (test_gradients.py,
# ROUNDING_ULPS). XLA reads XLA_FLAGS when its CPU backend
# starts (the first computation), which importing the render does not do.


def _render_options_for_every_program():
    from render._integrator import COMPILER_OPTIONS

    flags = os.environ.get("XLA_FLAGS", "")
    for name, value in COMPILER_OPTIONS.get("cpu", {}).items():
        if name not in flags:
            text = str(value).lower() if isinstance(value, bool) else str(value)
            flags = f"{flags} --{name}={text}".strip()
    os.environ["XLA_FLAGS"] = flags


_render_options_for_every_program()

import jax
import jax.random as jr
import pytest

jax.config.update("jax_enable_x64", True)


def _session_compilation_cache():
    """One persistent compilation cache for the test processes of this checkout
    (`.jax_test_cache/`, or $GLASSMILK_TEST_CACHE_DIR; "off" turns it off): a program that
    two test modules, the two workers of the default run, or the default and the slow run
    compile alike is compiled once. Entries are keyed by the program's hash and flags, so a
    changed source compiles afresh; writes are atomic (glassmilk.common). Programs that
    compile in under 0.5 s are not stored."""
    path = os.environ.get("GLASSMILK_TEST_CACHE_DIR") or os.path.join(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))), ".jax_test_cache")
    if path == "off":
        return
    from glassmilk.common import _enable_cache

    _enable_cache(path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


_session_compilation_cache()


@pytest.fixture
def getkey():
    """A function returning a fresh PRNG key on every call, the same sequence in every test."""
    counter = itertools.count()
    base = jr.PRNGKey(0)
    return lambda: jr.fold_in(base, next(counter))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module. Every XLA CPU executable
    holds memory mappings of its own; a process that keeps all of the suite's programs
    alive passes Linux's vm.max_map_count (65530 by default) and then crashes inside
    XLA's compiler (a segfault, not an error)."""
    yield
    jax.clear_caches()


# Tests that run with the slow ones (CI runs both: `.ci/run`), to keep the default run, the
# README's test command, under 10 minutes on 2 cores. Each is the longest of its kind in
# the default run (its compile and render, 18-66 s here); what it checks is still checked
# by CI, and the physics mutants' killers (tests/mutants.py) all stay in the default run.
SLOW_BY_BUDGET = {
    "tests/test_gradients.py::test_milk_gradients_with_frozen_sampling_match_same_key_differences[wholemilk]",
    "tests/test_gradients.py::test_milk_gradients_are_derivatives_of_the_expected_image[wholemilk]",
    "tests/test_gradients.py::test_glass_ior_gradients_match_finite_differences[1.5]",
    "tests/test_gradients.py::test_frozen_sampling_elsewhere_is_unbiased",
    "tests/test_render_forward.py::test_white_furnace_tree_is_exact[True]",
    "tests/test_fit_examples.py::test_fit_photo_quick",
    "tests/test_fit_examples.py::test_fit_beam_quick",
    "tests/test_fit_examples.py::test_fit_marble_quick",
    "tests/test_single_samples.py::test_default_is_sss_samples_and_an_explicit_count_changes_only_single_scattering",
    "tests/test_fit_random_walk.py::test_random_walk_fit_recovers_an_inverse_crime",
    "tests/test_fit_random_walk.py::test_ladder_from_the_command_line",
    "tests/test_fit_auto.py::test_auto_fit_without_a_change_is_one_rung",
    "tests/test_chunking.py::test_auto_chunk_image_equals_explicit_chunk_image",
    "tests/test_fit_steps.py::test_jacobian_equals_the_linearisation",
    "tests/test_path_random_walk.py::test_same_key_same_image_no_nan_and_the_specular_component",
    "tests/test_random_walk_nee.py::test_furnace_with_nee_is_the_environment_within_noise",
    "tests/test_render_pbd.py::test_gradients_are_finite_and_match_finite_differences_under_frozen_sampling",
    "tests/test_render_pbd.py::test_slab_matches_the_integral_of_the_profile",
    "tests/test_fit_photo.py::test_exposure_white_balance_and_light_scale_recovered_from_a_noise_free_target",
    "tests/test_model_auto.py::test_a_cheaper_choice_is_within_the_tolerance_of_the_random_walk",
    "tests/test_render_aov.py::test_sharded_render_equals_unsharded[milk_in_glass_sphere]",
    "tests/test_render_aov.py::test_components_add_up_to_the_image[milk_in_glass_sphere-random]",
    "tests/test_fit.py::test_fit_api_smoke",
    "tests/test_fit.py::test_exposure_per_target",
    "tests/test_render_translucent.py::test_marble_sphere_and_cylinder_match_side_on_and_are_never_black",
    "tests/test_gradients.py::test_milk_gradients_with_frozen_sampling_match_same_key_differences[albedo_near_1]",
    "tests/test_gradients.py::test_milk_gradients_are_derivatives_of_the_expected_image[albedo_near_1]",
    "tests/test_gradients.py::test_unfrozen_fixed_key_render_is_not_smooth_in_sigma_a",
    "tests/test_examples.py::test_example_quick[milk_in_glass_cup]",
    "tests/test_fit_photo.py::test_garbage_under_the_mask_changes_nothing_and_without_it_does",
    "tests/test_render_aov.py::test_components_add_up_to_the_image[glass_sphere-tree]",
    "tests/test_path_random_walk.py::test_bench_counts_walk_iterations[whitted]",
    "tests/test_gradients.py::test_milk_gradients_with_frozen_sampling_match_same_key_differences[optically_thin]",
    "tests/test_gradients.py::test_frozen_sampling_at_the_current_values_changes_nothing",
    "tests/test_fit_sampling.py::test_a_spent_budget_stops_the_fit_and_says_so",
    "tests/test_distributed.py::test_two_processes_render_glass_bit_for_bit",
    "tests/test_cli.py::test_render_and_bench_default_to_every_core",
    "tests/test_cli_home.py::test_compilation_cache_cold_then_warm",
    "tests/test_gradients.py::test_milk_gradients_are_derivatives_of_the_expected_image[optically_thin]",
    "tests/test_fit_examples.py::test_fit_milk_quick",
    "tests/test_gradients.py::test_glass_ior_gradients_match_finite_differences[1.02]",
    "tests/test_fit_photo.py::test_cli_fits_the_nuisances_of_a_photograph",
    "tests/test_random_walk.py::test_frozen_sampling_gradients_match_same_key_differences",
    # when the ray-shape queries were written out (render/_geometry.py `_dot3`: renders
    # 1.3-1.9x faster, compiles up to ~15 % slower) the default run went to 11.2 min here:
    "tests/test_gradients.py::test_glass_ior_gradients_match_finite_differences[2.4]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[sigma_a_1e-9]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[sigma_a_0]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[thin_sigma_s_1e-4]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[forward_g_0.95]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[backward_g_-0.9]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[index_matched_ior_1]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[ior_1_plus_1e-9]",
    "tests/test_gradients.py::test_gradient_is_finite_wherever_the_value_is[dense_sigma_s_1e3]",
    "tests/test_physics_fixes.py::test_single_scattering_under_a_glass_layer_differs_from_air_by_the_fresnel_factors[0.0-0.0]",
    "tests/test_physics_fixes.py::test_single_scattering_under_a_glass_layer_differs_from_air_by_the_fresnel_factors[35.0-50.0]",
    "tests/test_extremes.py::test_translucent_extremes_finite_values_and_gradients[float64-1e-07-1.0-None]",
    "tests/test_extremes.py::test_translucent_extremes_finite_values_and_gradients[float64-0.01-0.05-0.1]",
    "tests/test_render_forward.py::test_white_furnace_tree_is_exact[False]",
    "tests/test_path_random_walk.py::test_frozen_sampling_gradient_matches_same_key_differences",
    "tests/test_path_random_walk.py::test_non_scattering_walk_is_absorbing_glass_under_path_transport[inside-1.0]",
    "tests/test_path_random_walk.py::test_without_diffuse_surfaces_path_and_whitted_agree",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent
    for item in items:
        rel = pathlib.Path(str(item.path)).resolve().relative_to(root).as_posix()
        if f"{rel}::{item.name}" in SLOW_BY_BUDGET:
            item.add_marker(pytest.mark.slow)
