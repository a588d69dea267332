# Object-centric perception-domain (OCPD) state z_t of the Underwater C3-JEPA encoder
# (paper Eq. 1), published once per state step on /ocpd/state.
#
# header.stamp is the stamp of the synchronized camera set the state was encoded from
# (not the publish time); header.frame_id is the vehicle body frame.
std_msgs/Header header

# Names of the rows of `tokens`, in order. Default:
#   ["target", "gripper", "ctx3", "ctx4", "ctx5"]
# target/gripper are fused across the present cameras by held-out-view cross-attention;
# ctx3..ctx5 are the free context slots of the reference (rear) view.
string[] token_names
# Width of one token (128 in the shipped model).
uint32 token_dim
# Row-major float32 matrix [len(token_names), token_dim]: row i is token_names[i].
float32[] tokens

# Cameras of the configured rig, in the encoder's order, and whether each contributed an
# image to this state (false: missing or late past the sync slop, left out of fusion).
string[] camera_names
bool[] camera_present
# Row-major [2, len(camera_names)] visibility probabilities in [0, 1] of the bound objects:
# row 0 target, row 1 gripper, column j camera_names[j]. 0 for an absent camera.
float32[] visibility
# True when at least one camera is missing: the state is usable but degraded.
bool degraded

# Wall time from the newest camera stamp of the set to the publish of this message (s),
# and the encoder's own compute time (s).
float64 latency_s
float64 encode_time_s
# Identifier (content hash) of the encoder checkpoint and of the backbone that made this
# state; a predictor trained on a different encoder refuses it.
string model_id
string backbone_id
# Counter of states published by this encoder since it started (gaps reveal drops).
uint64 sequence
