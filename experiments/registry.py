"""The figures of the study: name -> (experiment module, config, caption).

Each module has `run(config: dict, out_dir: Path) -> dict`; the dict may hold `key_numbers` (label -> value)
that `peeropt figures` writes into figures/README.md under the figure, and `figure` (the PNG's file name).
"""

from __future__ import annotations

FIGURES: dict[str, tuple[str, str, str]] = {
    "motions": ("experiments.motions", "motions",
                "Peering motions on the fence + foliage scene at equal samples: rotation, horizontal, diagonal "
                "shift and the optimised plan, with SSIM/PSNR against the clean reference."),
    "density": ("experiments.density_sweep", "density_sweep",
                "Occlusion density sweep: visibility and SSIM gain of the integral over the centre image for D in "
                "[0, 0.9], with the statistical model's prediction."),
    "samples_aperture": ("experiments.samples_aperture", "samples_aperture",
                         "Quality against the number of samples N and the aperture width, with N_eff marked."),
    "masking": ("experiments.masking", "masking",
                "Occlusion masking: none, VDVI, depth and ground-truth masks on RGB and NIR renderings."),
    "autofocus": ("experiments.autofocus_accuracy", "autofocus",
                  "Autofocus: score curves with their peaks, and accuracy against occluder density."),
    "autofocus_layers": ("experiments.autofocus_layers", "autofocus_layers",
                         "The default autofocus's consistency layers on a dense independent scene (leaves of density "
                         "0.60 in front of a text target), beside the sharpness search's curve."),
    "autofocus_relative": ("experiments.autofocus_accuracy", "autofocus_relative",
                           "The F0 plane settings (relative detrended Tenengrad, 6 px, best relative peak) on the "
                           "50 procedural plane scenes."),
    "focal_stack": ("experiments.focal_stack", "focal_stack",
                    "A focal stack of 10 layers from near to far, with its timing."),
    "reach": ("experiments.reach", "reach",
              "The robot's reachable camera region with the reference motions and an optimised plan."),
    "camouflage": ("experiments.camouflage", "camouflage",
                   "Camouflage breaking: a camouflaged target in a single view and in the focused integral."),
    "scenes": ("experiments.fig_scenes", "scenes",
               "Each scene config: centre image, integral focused on the target, clean reference."),
    "visibility_model": ("experiments.visibility_model", "visibility_model",
                         "The statistical model of occlusion removal (visible fraction 1 - D, variance D(1-D)/N_eff) "
                         "against Monte Carlo over D, N and the aperture."),
    "planning": ("experiments.planning_table", "planning_table",
                 "Optimised plans against the best reference motion on 20 procedural scenes at equal samples "
                 "inside the same reach: unseen fraction, mean visibility and SSIM of the rendered integral."),
    "real_data": ("experiments.real_data", "real_data",
                  "Real data (F0): one input image and integrals of all 382 images on world planes."),
    "autofocus_f0": ("experiments.autofocus_f0", "autofocus_f0",
                     "Autofocus on the real F0 recording: score curve and the focused integral."),
    "refine_poses": ("experiments.refine_poses", "refine_poses",
                     "Pose refinement by focusing: perturbed poses of 20 simulated scenes refined on the target "
                     "plane (integral before / after / with true poses, errors per image), and F0."),
    "refine_poses_eval": ("experiments.refine_poses_eval", "refine_poses_eval",
                          "Pose refinement on 12 scenes of the independent evaluation generator (held-out seed): the "
                          "alignment error on the target before and after, with true masks, VDVI masks and none."),
    "autofocus_eval": ("experiments.autofocus_eval.run", "autofocus_eval",
                       "Autofocus on 100 scenes of the independent evaluation generator (the tuning seed): the "
                       "fraction within the one-pixel depth of field against density and occluder distance, the "
                       "sharpness search (the old default) against the layers search."),
    "autofocus_eval_heldout": ("experiments.autofocus_eval.run", "autofocus_eval_heldout",
                               "The same on the held-out seed, never tuned on."),
    "autofocus_eval_default": ("experiments.autofocus_eval.run", "autofocus_eval_default",
                               "The default search (layers: the farthest consistency surface) on the 100 tuning "
                               "scenes."),
    "autofocus_eval_heldout_default": ("experiments.autofocus_eval.run", "autofocus_eval_heldout_default",
                                       "The default search on the 100 held-out scenes, never tuned on."),
    "autofocus_eval_heldout_compare": ("experiments.autofocus_eval.run", "autofocus_eval_heldout_compare",
                                       "The old default (the sharpness search) against the new (the layers "
                                       "search) on the 100 held-out scenes: accuracy by occluder density, by the "
                                       "densest occluder's distance ratio and by band."),
    "autofocus_eval_combined": ("experiments.autofocus_eval.run", "autofocus_eval_combined",
                                "The combined search (the farther of the layers and the sharpness results; the "
                                "default until 2026-12-16 evening) on the 100 tuning scenes."),
    "autofocus_eval_heldout_combined": ("experiments.autofocus_eval.run", "autofocus_eval_heldout_combined",
                                        "The combined search on the 100 held-out scenes, never tuned on."),
}
