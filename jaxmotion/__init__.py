"""Frame-distance metrics and motion graphs for motion capture, in JAX.

jaxmotion loads BVH and ASF/AMC clips, computes whole-body momentum from a segment mass model and all-pairs
frame distances (Kovar's point cloud, momentum, hybrid), and builds, measures and learns motion graphs.
"""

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
from ._data import MOCAP_ENV_VAR as MOCAP_ENV_VAR
from ._data import mocap_dir as mocap_dir
from ._distances import Candidates as Candidates
from ._distances import momentum_distance as momentum_distance
from ._distances import point_cloud_candidates as point_cloud_candidates
from ._distances import point_cloud_distance as point_cloud_distance
from ._errors import MotionFileError as MotionFileError
from ._fitting import FitResult as FitResult
from ._fitting import FittingProblem as FittingProblem
from ._fitting import MetricWeights as MetricWeights
from ._fitting import TransitionCost as TransitionCost
from ._fitting import TransitionWindow as TransitionWindow
from ._fitting import candidate_costs as candidate_costs
from ._fitting import cost_scales as cost_scales
from ._fitting import costable_pairs as costable_pairs
from ._fitting import expected_transition_cost as expected_transition_cost
from ._fitting import fit_metric_weights as fit_metric_weights
from ._fitting import fitting_problem as fitting_problem
from ._fitting import foot_contacts as foot_contacts
from ._fitting import metric_distance as metric_distance
from ._fitting import metric_matrix as metric_matrix
from ._fitting import mirror_joint_groups as mirror_joint_groups
from ._fitting import nearest_candidates as nearest_candidates
from ._fitting import soft_transition_weights as soft_transition_weights
from ._fitting import top_transitions as top_transitions
from ._fitting import transition_cost as transition_cost
from ._fitting import uniform_weights as uniform_weights
from ._graph import MotionGraph as MotionGraph
from ._graph import Pruning as Pruning
from ._graph import SweepResult as SweepResult
from ._graph import average_transition_distance as average_transition_distance
from ._graph import density as density
from ._graph import graph_from_transitions as graph_from_transitions
from ._graph import motion_graph as motion_graph
from ._graph import prune as prune
from ._graph import strongly_connected_components as strongly_connected_components
from ._graph import sweep as sweep
from ._kinematics import axis_rotation as axis_rotation
from ._kinematics import end_site_positions as end_site_positions
from ._kinematics import euler_to_matrix as euler_to_matrix
from ._kinematics import fold_root as fold_root
from ._kinematics import forward_kinematics as forward_kinematics
from ._kinematics import matrix_to_euler as matrix_to_euler
from ._kinematics import matrix_to_quaternion as matrix_to_quaternion
from ._kinematics import quaternion_to_matrix as quaternion_to_matrix
from ._kinematics import resample as resample
from ._kinematics import rotation_exp as rotation_exp
from ._kinematics import rotation_log as rotation_log
from ._kinematics import slerp as slerp
from ._kinematics import trim as trim
from ._momentum import Momentum as Momentum
from ._momentum import momentum as momentum
from ._motion import Motion as Motion
from ._motion import Skeleton as Skeleton
from ._motion import load as load
from ._synthesis import Synthesis as Synthesis
from ._synthesis import Walk as Walk
from ._synthesis import blend_frames as blend_frames
from ._synthesis import concatenate as concatenate
from ._synthesis import ease_weights as ease_weights
from ._synthesis import follow_path as follow_path
from ._synthesis import random_walk as random_walk
from ._synthesis import synthesize as synthesize
from ._transitions import METRICS as METRICS
from ._transitions import Thresholds as Thresholds
from ._transitions import TransitionDatabase as TransitionDatabase
from ._transitions import local_minima as local_minima
from ._transitions import normalised_distance as normalised_distance
from ._transitions import transition_database as transition_database
from ._transitions import transition_mask as transition_mask

# The distribution jax-diffphys's version; tests/test_foundation.py checks it against pyproject.toml.
__version__ = "0.1.0"
