"""Chains of modules of any type that carry their own weight (issue 15).

A :class:`Chain` is a series of segments, base first: ExtenSA-type bellows modules (any
N, :mod:`~softctl.models.extensa`), foldable modules with their straight arms
(:mod:`~softctl.models.foldable`) and multi-DOF silicone modules
(:mod:`~softctl.models.multidof`), each with its own parameters, optional rigid sections
between them, and a base mounted in any orientation under gravity. To every caller it is
an :class:`~softctl.models.base.ArmModel` like the others: ``n_inputs`` pressures (every
segment's, base first), ``input_names`` (``s1.P1`` ...), ``pressure_limits``, a payload (kg
at the tip) as the scalar input ``payload``, and ``equations(ops, ...)`` written once for
numpy batches and CasADi expressions.

Frames
------
Every position is in the chain's base frame: origin at the centre of the first segment's
base, z along its unbent axis (as for the single models; a foldable segment's frame is its
base centroid with the paper's axes). Segment ``j`` starts where segment ``j - 1`` (and the
rigid section after it) ends, with that end's orientation: an ExtenSA or silicone module
ends at its end plate (the constant-curvature transform, eq. 15 of 001 and the
Rodrigues bend rotation), a foldable module at its arm tip with the top plate's
orientation. A rigid section (``Rigid``) after a segment is a translation in that end frame
followed by a turn ``twist`` about its z axis (001's dead sections are ``Rigid((0, 0, d))``).
The base's orientation in the world is a rotation ``Q`` (columns: the base axes in world
coordinates); gravity acts along ``-z`` of the world, i.e. along ``Q^T (0, 0, -1)`` in the
base frame. ``upright``: ``Q = I`` (the arm points up); ``hanging``: the ExtenSA paper's
inverted mount, base z pointing down (gravity along +z of the base frame, as in eq. 19);
``horizontal``: base z along the world's +x and base x up (gravity along -x of the base
frame: bending toward +x lifts the arm).

Loads: one rule for every segment
---------------------------------
Segment ``j`` carries everything distal of its deformable part: its own distal mass, the
segments after it, the rigid sections, the payload. Following the ExtenSA paper (eq. 19,
Fig. 5: the load "exerts a bending torque around the center fixing point of the arm as
well as a pulling force along the centerline"), the load on segment ``j`` is the wrench of
those weights about the centre ``o_j`` of its base, expressed in its end frame ``R_j``::

    F = m_d g,    M = sum_k (r_k - o_j) x m_k g,    w_j = (F_z, M_x, M_y) of (R_j^T F, R_j^T M)

(``m_d`` the carried mass, ``r_k`` the mass points, ``g`` the gravity vector). Twist about
the end normal (``M_z``) and shear are carried by the structure: none of the three papers'
models has a torsional or shear degree of freedom. A wrench on the end acts on the
segment's actuators as the statically equivalent set of axial forces at their positions,
exactly as the pressure forces do (:func:`equivalent_forces`, least-norm and unique for
three actuators), so each module's own pressure model gives its loaded pose:

* ExtenSA: the forces ``f_i`` add ``f_i / A`` to the bellows pressures in the force balance
  (eqs. 1-16). This is the corrected eq. 16/17 in vector form: ``l_m = l_free + F_z/(N k)``,
  ``b = b_free + (M_y, -M_x) / (N k R^2 / 2)``; with one segment, no own mass and a
  payload hanging it is eq. 19 solved exactly (``payload_model="exact"`` of
  :class:`~softctl.models.extensa.BellowsArm`). Stiffness law: the bellows' axial spring
  ``k`` of eq. 1 (axial ``N k``, bending ``N k R^2 / 2 = A R C1``).
* Foldable: the forces ``f_i`` at the corners A, B, C of the top plate (circumradius
  ``a / sqrt(3)``, at -60, 180, 60 deg) add ``f_i / k`` to the elongation of every slice of
  bellows ``i`` (eqs. 1-3: ``F_i = k dL_i``), and the paper's slice geometry (eqs. 6-18, the
  beam-model tilt ``theta = 1.5 u`` of eq. 8) gives the pose. Stiffness law: the paper's
  own slice model; linearised at the straight pose it resists a moment with
  ``2 k a^2 / 3`` N m/rad per slice (``k a^2 / (1.5 N)`` for the actuator; 9.6 N m/rad for
  Table 1), from ``k`` = 23 000 N/m (section 3.1) and ``a`` (Table 1). Like ExtenSA's, the
  load is lumped: every slice takes the actuator's load (the moment about its base, the
  largest along it).
* Silicone module: the forces strain the channels by ``f_j / EA_ch`` with
  ``EA_ch = A_ch P_REF (1 + s Q) / a`` (:func:`~softctl.models.multidof.channel_axial_stiffness`:
  the fitted pressure law's stiffness, antagonistic stiffening included), then the
  least-squares CC map. Stiffness law: axial ``n EA_ch / l``, bending
  ``n b^2 EA_ch / (2 l)`` (0.53 N m/rad for the 150 mm module); ``A_ch`` from the
  module's section (:func:`~softctl.models.multidof.channel_geometry`).

Masses (kg)
-----------
Each deformable part is lumped on two nodes (the usual lumped-mass split): half at its base
(carried only by the segments before it) and half at its end. ExtenSA: ``arm_mass``
(0.8 kg, Table I of 003: two plates and six bellows). Foldable:
:func:`~softctl.models.foldable.module_masses` (bellows walls, ``N + 1`` nylon plates,
0.48 kg for Table 1) plus the straight arm (0.088 kg) at its midpoint. Silicone module:
``linear_density * length`` (Ecoflex 00-50, 1.07 g/cm^3, times the section of
:func:`~softctl.models.multidof.section_area`: 0.149 kg for 150 mm). A segment's ``mass``
replaces the estimate's total (same split). A rigid section's ``mass`` sits at its
midpoint; the payload at the tip. Gravity 0 (or no mass at all) gives exactly the
weightless models.

Solving the equilibrium
-----------------------
The loads depend on the poses and the poses on the loads: one nonlinear system of
``3 S`` equations (``S`` segments) in the loads ``w`` (N, N m, N m per segment),
``w - W(pose(w)) = 0``, solved by Newton's method from ``w0 = W(pose(0))``. The same
equation code gives the residual and its exact Jacobian in both backends: numpy
evaluates it on forward-mode dual numbers (:mod:`softctl.models._dual`) and iterates to
convergence (batched, damped where a full step would increase the residual; a sample
without an equilibrium near the weightless pose, a chain that buckles, is an error naming
it); CasADi unrolls ``newton_steps`` Newton steps (default :data:`NEWTON_STEPS`) in the
expression, so the MPC and EKF differentiate the loaded equilibrium itself: by default
the derivatives are cut through the iterations and restored by the last step (the implicit
function theorem: exact first derivatives at a tenth of the cost; ``derivatives="unrolled"``
differentiates every step, exact second derivatives too). The output ``residual``
(``3 S``, N and N m) says how well the equilibrium was met.

The lumped load rule is not the gradient of an energy (the paper's eq. 19 is not), so a
chain loaded far beyond its stiffness can have several equilibria; the one found is the one
Newton's method reaches from the weightless load. Where gravity acts along a straight chain
(equal pressures, no bending) it is the minimum of the bellows' energy and the weights'
potential (tested).
"""
from .equilibrium import MAX_ITER, NEWTON_STEPS, PAYLOAD_MODELS, chain_equations
from .files import FILE_FORMAT, chain_toml, load_chain
from .model import Chain, ChainPose
from .params import GRAVITY, ORIENTATIONS, ChainParams, Rigid, Segment
from .segments import KINDS, equivalent_forces

__all__ = ["Chain", "ChainParams", "ChainPose", "Segment", "Rigid", "load_chain", "chain_toml", "FILE_FORMAT",
           "KINDS", "ORIENTATIONS", "GRAVITY", "NEWTON_STEPS", "MAX_ITER", "PAYLOAD_MODELS", "chain_equations",
           "equivalent_forces"]
