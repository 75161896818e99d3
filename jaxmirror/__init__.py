"""Mirror shape recovery for non-central catadioptric cameras, in JAX.

A pinhole camera sees a rotationally symmetric mirror; jaxmirror projects known scene curves through it
exactly, recovers the mirror points from image curves by integrating an ODE, and calibrates conic mirrors by
gradient.
"""

from . import _xla_flags  # noqa: F401, I001 (first: it sets XLA_FLAGS before the imports below start JAX's backend)
from . import _rigs as rigs  # noqa: F401 (the example rigs, as a namespace)
from ._calibration import Calibration as Calibration
from ._calibration import calibrate_conic as calibrate_conic
from ._calibration import cramer_rao_bound as cramer_rao_bound
from ._calibration import sheet_height as sheet_height
from ._calibration import surface_error as surface_error
from ._camera import Camera as Camera
from ._conic_fit import ConicFit as ConicFit
from ._conic_fit import FitResult as FitResult
from ._conic_fit import LiteralConicFit as LiteralConicFit
from ._conic_fit import conic_from_points as conic_from_points
from ._conic_fit import conic_from_three_points as conic_from_three_points
from ._curves import Circle as Circle
from ._curves import CurveProjection as CurveProjection
from ._curves import FunctionCurve as FunctionCurve
from ._curves import LineSegment as LineSegment
from ._curves import Polygon as Polygon
from ._curves import SceneCurve as SceneCurve
from ._curves import project_curve as project_curve
from ._flow import savitzky_golay as savitzky_golay
from ._initial_values import ClosedContour as ClosedContour
from ._initial_values import ConicStart as ConicStart
from ._initial_values import ContourResult as ContourResult
from ._initial_values import closed_contour_start as closed_contour_start
from ._initial_values import conic_initial_point as conic_initial_point
from ._initial_values import conic_start as conic_start
from ._initial_values import point_on_ray as point_on_ray
from ._mirrors import Conic as Conic
from ._mirrors import MirrorOfRevolution as MirrorOfRevolution
from ._mirrors import Polynomial as Polynomial
from ._mirrors import RevolutionSurface as RevolutionSurface
from ._recovery import Recovery as Recovery
from ._recovery import RecoveryResult as RecoveryResult
from ._recovery import paper_system as paper_system
from ._recovery import recover_curve as recover_curve
from ._recovery import recover_path as recover_path
from ._recovery import specular_system as specular_system
from ._reflection import FOUND as FOUND
from ._reflection import NOT_CONVERGED as NOT_CONVERGED
from ._reflection import NOT_FINITE as NOT_FINITE
from ._reflection import NOT_VISIBLE as NOT_VISIBLE
from ._reflection import OUTSIDE_IMAGE as OUTSIDE_IMAGE
from ._reflection import Projection as Projection
from ._reflection import ProjectionStatus as ProjectionStatus
from ._reflection import bisector as bisector
from ._reflection import forward_project as forward_project
from ._reflection import reflection_residual as reflection_residual
from ._rig import Pose as Pose
from ._rig import Rig as Rig
from ._rig import RigProjection as RigProjection
from ._rig import rotation_matrix as rotation_matrix
from ._rig_calibration import RigCalibration as RigCalibration
from ._rig_calibration import calibrate_rig as calibrate_rig
from ._rig_calibration import initial_poses as initial_poses
from ._rig_calibration import rig_cramer_rao_bound as rig_cramer_rao_bound
from ._rk4 import rk4 as rk4

# The distribution jax-diffphys's version; tests/test_foundation.py checks it against pyproject.toml.
__version__ = "0.1.0"
