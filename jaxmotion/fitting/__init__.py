"""Learning the weights of a frame-distance metric from the quality of the transitions it would choose.

A metric (Kovar's windowed point cloud with per-joint and per-window-frame weights, plus weighted linear and
angular momentum terms) is judged by the transitions it selects. Each candidate transition `(i, j)` (blend the
window of database frames `i .. i+k-1` into the window `j .. j+k-1`, then continue at `j+k`) has a cost
measured on the blended motion itself (`transition_cost`). A soft selection (`soft_transition_weights`) turns a
metric's distance matrix into a differentiable distribution over candidates: per source frame a softmin over
the candidate targets, and a soft threshold that keeps a fixed fraction of source frames (the graph density).
The expected cost of the chosen transitions is then differentiable in the metric's weights and is minimised
by Adam (`fit_metric_weights`).

Only candidates are blended and costed (`nearest_candidates`: the nearest few per source window under a
family of metrics; `candidate_costs` in fixed-shape compiled batches), and the fit evaluates the metric at
those candidates only, by the closed form of Kovar's alignment (`metric_distance`). Held-out comparisons take
the same number of transitions from every metric, by rank (`top_transitions`), and the all-pairs matrix of a
metric comes from the tiled kernel (`metric_matrix`).

Beyond the separable weight (joint weight times window-frame weight), `uniform_weights(rank=r)` starts a
per-joint, per-frame weight of rank `r` (`r` separable components; the all-pairs kernel stays O(N² (J + k))
per component) and `uniform_weights(cells=True)` the full one; `fit=(..., "rank")` or `("cells",)` fit them.
The blend length is fitted with the metric from candidates costed at several lengths
(`candidate_costs(blend=...)`, `fitting_problem(blend_costs=...)`, `uniform_weights(blends=...)`,
`fit=(..., "blend")`): the loss is then the expected cost under a softmax mixture of the lengths.
"""

from ._candidates import candidate_costs as candidate_costs
from ._candidates import costable_pairs as costable_pairs
from ._candidates import nearest_candidates as nearest_candidates
from ._candidates import top_transitions as top_transitions
from ._cost import TransitionCost as TransitionCost
from ._cost import TransitionWindow as TransitionWindow
from ._cost import cost_scales as cost_scales
from ._cost import foot_contacts as foot_contacts
from ._cost import transition_cost as transition_cost
from ._metric import FittingProblem as FittingProblem
from ._metric import MetricWeights as MetricWeights
from ._metric import fitting_problem as fitting_problem
from ._metric import metric_distance as metric_distance
from ._metric import metric_matrix as metric_matrix
from ._metric import uniform_weights as uniform_weights
from ._optimise import WeightFit as WeightFit
from ._optimise import fit_metric_weights as fit_metric_weights
from ._optimise import mirror_joint_groups as mirror_joint_groups
from ._selection import expected_transition_cost as expected_transition_cost
from ._selection import soft_transition_weights as soft_transition_weights
