"""The MyoSuite leg (PyPI ``myo-sim``) as warpmuscle kinematics, bone meshes and muscle paths.

MyoSuite's MyoLeg is a MuJoCo conversion of the Rajagopal et al. (2016) OpenSim full-body model.
``myo-sim`` ships it as four MJCF fragments under ``myo_sim/models/leg/assets/`` (``myolegs_assets.xml``:
defaults, meshes and the knee's joint-equality polynomials; ``myolegs_chain.xml``: the body tree;
``myolegs_tendon.xml``: spatial tendons; ``myolegs_muscle.xml``: muscle actuators) and no top-level
file; :func:`model_path` composes one that includes the four fragments, with the pelvis fixed in the
world (no free joint; as in ``myo_sim.build.compose.build_legs_spec``, which also only adds sensors).

:func:`load_leg` converts one leg into :class:`warpmuscle.kinematics.Skeleton` form. What was found
in the model (myo-sim 0.2.4, MuJoCo 3.x):

- **Bodies.** ``pelvis`` (root, fixed at its MJCF pose) -> ``femur_r`` -> ``tibia_r`` and
  ``femur_r`` -> ``patella_r``; the patella is a child of the femur, moved by three knee-coupled
  joints ("beta" joints). There are no intermediate bodies.
- **Joints.** ``femur_r``: hinges ``hip_flexion_r`` (axis z), ``hip_adduction_r`` (x),
  ``hip_rotation_r`` (y). ``tibia_r``: slides ``knee_angle_translation2_r``,
  ``knee_angle_translation1_r``, hinge ``knee_angle_r``, hinges ``knee_angle_rotation2_r``,
  ``knee_angle_rotation3_r``. ``patella_r``: slides ``knee_angle_beta_translation2_r``,
  ``knee_angle_beta_translation1_r``, hinge ``knee_angle_beta_rotation1_r``. The seven knee joints
  other than ``knee_angle_r`` are coupled to it by ``<equality><joint polycoef=...>``.
- **Coupling convention.** MuJoCo's joint equality is
  ``q1 - q1_0 = c0 + c1 d + c2 d^2 + c3 d^3 + c4 d^4`` with ``d = q2 - q2_0`` (``q_0`` = ``qpos0``,
  the joints' ``ref``), and MuJoCo's hinges and slides move by ``q - q_0``. A Skeleton joint value is
  therefore the displacement ``qpos - qpos0``, and the polynomial carries over unchanged. Every
  joint of this model has ``qpos0 = 0`` (no ``ref``), so Skeleton values equal MuJoCo's ``qpos``.
  Note ``c0 != 0`` for the patella joints: at ``knee_angle_r = 0`` the patella is displaced from its
  body frame (the test sets every coupled joint from its polynomial, never from MuJoCo's soft
  constraint solver).
- **Knee sign.** ``knee_angle_r`` turns about ``(-4e-10, -0.0707, -0.9975)`` (close to ``-z`` of the
  femur frame) with range [0, 120] deg: **positive knee_angle_r is flexion** (at +90 deg the ankle
  lies at femur-frame x = -0.40 m, posterior), as in Rajagopal's model and opposite to gait2392,
  whose ``knee_angle_r`` is negative in flexion. ``hip_flexion_r`` > 0 is flexion in both.
- **Meshes.** MuJoCo recentres every mesh on load: ``model.mesh_vert`` holds the vertices in the
  mesh's inertial frame (centre of mass at the origin, principal axes as the axes), and
  ``model.mesh_pos``/``mesh_quat`` record that frame, ``v_mesh = R(mesh_quat)^T (s * v_file -
  mesh_pos)``. The geoms have no pose of their own in the MJCF, so the compiler moved the frame
  into them: ``geom_pos``/``geom_quat`` equal ``mesh_pos``/``mesh_quat``. Hence the STL vertices
  are **already in the body frame** (mesh-to-body transform = identity, to within 1e-15), and
  ``R(geom_quat) @ mesh_vert + geom_pos`` reproduces them to 1e-8 m (``mesh_vert`` is float32).
  :class:`BoneMesh` stores the transform computed from those arrays, not the assumption.
- **Tendons.** Of ``bflh_r, bfsh_r, grac_r, psoas_r, iliacus_r, piri_r, recfem_r, sart_r``, four
  wrap: ``bfsh_r`` (cylinder ``BF_at_gastroc_wrap_r``, tibia), ``grac_r`` (cylinder
  ``GR_at_condyles_wrap_r``, tibia), ``iliacus_r`` (sphere ``IL_at_brim_wrap_r``, pelvis) and
  ``recfem_r`` (cylinder ``KnExt_at_fem_wrap_r``, femur); ``bflh_r, psoas_r, piri_r, sart_r`` are
  sites only (MyoSuite removed psoas's ``PS_at_brim`` wrap), so their polyline through the sites is
  exactly MuJoCo's ``ten_length``. With the other dofs at 0, over hip flexion -30..95 deg and knee
  flexion 0..90 deg: iliacus wraps for hip flexion below ~33 deg (up to 9.8 mm longer than its
  polyline) and over the whole knee sweep (2.1 mm), gracilis wraps over the whole hip sweep
  (3.6 mm) and knee flexion below ~36 deg (2.9 mm), bfsh only for knee flexion above ~74 deg
  (0.9 mm), and recfem's wrap never engages (MuJoCo's length equals the polyline to 1e-13 m).
- **F_max and L_opt.** Not stored as such: a MuJoCo muscle actuator's ``gainprm`` is
  ``(range0, range1, force, scale, lmin, lmax, vmax, fpmax, fvmax)``, so ``F_max = gainprm[2]``
  (compiled ``model.actuator_gainprm``; MuJoCo fills it from ``scale`` when negative), and its
  optimal length is derived from ``lengthrange`` and ``range`` exactly as MuJoCo's
  ``mju_muscleGain`` does, ``L0 = (lengthrange1 - lengthrange0) / (range1 - range0)`` (with the
  tendon length ``LT = lengthrange0 - range0 * L0``). The model does not record how the converter
  chose ``range``; ``L0`` is MuJoCo's optimal length under a rigid tendon, related to but not the
  same as OpenSim's ``optimal_fiber_length`` (a pennated fibre projects ``cos(pennation)`` of its
  length onto the path). For ``bflh_r``,
  ``piri_r`` and ``recfem_r`` ``range`` is exactly ``(0.1, 1.8)``, which looks like bounds rather
  than a fit, so their ``L0`` (0.122, 0.042, 0.171 m) is the least trustworthy.

Three muscles of the study are absent from MyoSuite: inferior gemellus, pectineus and quadratus
femoris. Their paths come from OpenSim's gait2392 model (:data:`GAIT2392_MUSCLES`); its femur_r
frame is MyoSuite's (piriformis's femoral point is ``(-0.0148, -0.0036, 0.0437)`` m in both), while
Rajagopal's model redefined the pelvis points (piriformis's differ by 2-4 cm), so the pelvis frames
cannot be matched point for point; the gait2392 points lie 1.3-4.4 mm from MyoSuite's bone meshes,
except the gemellus origin at 15.5 mm from the low-resolution pelvis mesh (see
:data:`GAIT2392_MUSCLES`).

Units: metres, radians, newtons, pascals. Quaternions ``(w, x, y, z)``.

The package is split along three seams: :mod:`.assets` (locating ``myo-sim``, composing and
compiling the MJCF), :mod:`.convert` (the leg as warpmuscle kinematics, meshes and paths) and
:mod:`.reference` (MuJoCo's own poses, tendon lengths and moment arms). Everything public is
re-exported here.
"""

from __future__ import annotations

from .assets import (MyoSuiteModelError, MyoSuiteUnavailable, load_mujoco_model, mesh_dir, model_path, model_xml,
                     models_dir)
from .convert import (GAIT2392_MUSCLES, GAIT2392_PIRIFORMIS, GAIT2392_SOURCE, MYOSUITE_MUSCLES, SPECIFIC_TENSION,
                      BoneMesh, MusclePath, MyoLeg, PathPoint, load_leg, muscle_volume, polyline_length,
                      site_path_world)
from .reference import mujoco_moment_arms, mujoco_poses, mujoco_qpos, mujoco_tendon_lengths

__all__ = [
    "MyoSuiteUnavailable",
    "MyoSuiteModelError",
    "SPECIFIC_TENSION",
    "MYOSUITE_MUSCLES",
    "GAIT2392_MUSCLES",
    "GAIT2392_SOURCE",
    "PathPoint",
    "MusclePath",
    "BoneMesh",
    "MyoLeg",
    "models_dir",
    "mesh_dir",
    "model_xml",
    "model_path",
    "load_mujoco_model",
    "load_leg",
    "mujoco_qpos",
    "mujoco_poses",
    "mujoco_tendon_lengths",
    "mujoco_moment_arms",
    "site_path_world",
    "polyline_length",
    "muscle_volume",
]
