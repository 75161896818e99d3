"""Frame-distance metrics and motion graphs for motion capture, in JAX.

jaxmotion loads BVH and ASF/AMC clips, computes whole-body momentum from a segment mass model and all-pairs
frame distances (Kovar's point cloud, momentum, hybrid), and builds, measures and learns motion graphs.
"""

from . import _xla_flags  # noqa: F401, I001 (first: it sets XLA_FLAGS before the imports below start JAX's backend)
from . import _cache
from ._alignment import Alignment as Alignment
from ._alignment import floor_alignment as floor_alignment
from ._alignment import rotate_y as rotate_y
from ._asf_amc import read_amc as read_amc
from ._asf_amc import read_asf as read_asf
from ._body import BANDAI_SEGMENTS as BANDAI_SEGMENTS
from ._body import CMU_SEGMENTS as CMU_SEGMENTS
from ._body import DEFAULT_GIRTHS as DEFAULT_GIRTHS
from ._body import PLAGENHOEF_MALE_PERCENT as PLAGENHOEF_MALE_PERCENT
from ._body import SEGMENTS as SEGMENTS
from ._body import BodyModel as BodyModel
from ._body import body_model as body_model
from ._body import skeleton_bones as skeleton_bones
from ._bvh import read_bvh as read_bvh
from ._bvh import write_bvh as write_bvh
from ._cache import CACHE_DIR_ENV_VAR as CACHE_DIR_ENV_VAR
from ._cache import NO_CACHE_ENV_VAR as NO_CACHE_ENV_VAR
from ._cache import cache_dir as cache_dir
from ._cache import disable_compilation_cache as disable_compilation_cache
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._clip_database import ClipDatabase as ClipDatabase
from ._clip_database import clip_database as clip_database
from ._clips import at_rate as at_rate
from ._clips import concatenate as concatenate
from ._clips import fold_root as fold_root
from ._clips import resample as resample
from ._clips import trim as trim
from ._data import MOCAP_ENV_VAR as MOCAP_ENV_VAR
from ._data import mocap_dir as mocap_dir
from ._distances import Candidates as Candidates
from ._distances import momentum_distance as momentum_distance
from ._distances import point_cloud_candidates as point_cloud_candidates
from ._distances import point_cloud_distance as point_cloud_distance
from ._errors import MotionFileError as MotionFileError
from ._graph import MotionGraph as MotionGraph
from ._graph import Pruning as Pruning
from ._graph import average_transition_distance as average_transition_distance
from ._graph import density as density
from ._graph import graph_from_transitions as graph_from_transitions
from ._graph import motion_graph as motion_graph
from ._graph import prune as prune
from ._graph import strongly_connected_components as strongly_connected_components
from ._io import load as load
from ._kinematics import end_site_positions as end_site_positions
from ._kinematics import forward_kinematics as forward_kinematics
from ._library import Library as Library
from ._library import leg_length as leg_length
from ._library import load_library as load_library
from ._momentum import Momentum as Momentum
from ._momentum import momentum as momentum
from ._motion import Motion as Motion
from ._motion import Skeleton as Skeleton
from ._path import follow_path as follow_path
from ._path_search import EdgeTrajectories as EdgeTrajectories
from ._path_search import PathFollowing as PathFollowing
from ._path_search import TurningLimits as TurningLimits
from ._path_search import WalkSearch as WalkSearch
from ._path_search import branch_and_bound_walk as branch_and_bound_walk
from ._path_search import edge_trajectories as edge_trajectories
from ._path_search import place_on_path as place_on_path
from ._path_search import search_walk as search_walk
from ._path_search import turning_limits as turning_limits
from ._path_search import walk_error as walk_error
from ._rotations import axis_rotation as axis_rotation
from ._rotations import euler_to_matrix as euler_to_matrix
from ._rotations import matrix_to_euler as matrix_to_euler
from ._rotations import matrix_to_quaternion as matrix_to_quaternion
from ._rotations import quaternion_to_matrix as quaternion_to_matrix
from ._rotations import rotation_exp as rotation_exp
from ._rotations import rotation_log as rotation_log
from ._rotations import slerp as slerp
from ._sparse_transitions import TransitionSet as TransitionSet
from ._sparse_transitions import sparse_transitions as sparse_transitions
from ._sweep import SweepResult as SweepResult
from ._sweep import ThresholdGrid as ThresholdGrid
from ._sweep import report_configurations as report_configurations
from ._sweep import sweep as sweep
from ._sweep import threshold_ranges as threshold_ranges
from ._synthesis import Synthesis as Synthesis
from ._synthesis import Walk as Walk
from ._synthesis import blend_frames as blend_frames
from ._synthesis import ease_weights as ease_weights
from ._synthesis import random_walk as random_walk
from ._synthesis import synthesize as synthesize
from ._transitions import METRICS as METRICS
from ._transitions import Thresholds as Thresholds
from ._transitions import TransitionDatabase as TransitionDatabase
from ._transitions import local_minima as local_minima
from ._transitions import normalised_distance as normalised_distance
from ._transitions import transition_database as transition_database
from ._transitions import transition_mask as transition_mask
from .fitting import FittingProblem as FittingProblem
from .fitting import MetricWeights as MetricWeights
from .fitting import TransitionCost as TransitionCost
from .fitting import TransitionWindow as TransitionWindow
from .fitting import WeightFit as WeightFit
from .fitting import candidate_costs as candidate_costs
from .fitting import cost_scales as cost_scales
from .fitting import costable_pairs as costable_pairs
from .fitting import expected_transition_cost as expected_transition_cost
from .fitting import fit_metric_weights as fit_metric_weights
from .fitting import fitting_problem as fitting_problem
from .fitting import foot_contacts as foot_contacts
from .fitting import metric_distance as metric_distance
from .fitting import metric_matrix as metric_matrix
from .fitting import mirror_joint_groups as mirror_joint_groups
from .fitting import nearest_candidates as nearest_candidates
from .fitting import soft_transition_weights as soft_transition_weights
from .fitting import top_transitions as top_transitions
from .fitting import transition_cost as transition_cost
from .fitting import uniform_weights as uniform_weights

# JAX's persistent compilation cache in a user folder, unless JAXMOTION_NO_CACHE is set (see _cache.py).
_cache.enable_at_import()

# The distribution jax-diffphys's version; tests/test_foundation.py checks it against pyproject.toml.
__version__ = "0.1.0"
