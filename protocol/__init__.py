"""dfd.protocol: everything a learner and a worker must agree on bit for bit.

Result records (:mod:`.records`), the shared noise table (:mod:`.noise`), the θ broadcast
(:mod:`.codec`; between keyframes sign deltas, :mod:`.delta`, or exact replays of each update,
:mod:`.replay`; beats between updates, :mod:`.beat`), the policy's parameter layout and forward
pass (:mod:`.policy`), observation statistics (:mod:`.normalizer`), the run config
(:mod:`.runconfig`) and every Zenoh key (:mod:`.keys`). Every decoder raises
:class:`ProtocolError` and nothing else on bad input.
"""

from dfd.protocol.codec import (
    MAX_THETA_BYTES,
    ThetaMessage,
    decode_theta,
    encode_theta,
)
from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import DISCOVER_CONFIG, Keys, parse_results_key, run_id_of_key
from dfd.protocol.noise import DEFAULT_TABLE_SEED, DEFAULT_TABLE_SIZE, NoiseTable
from dfd.protocol.normalizer import RunningStat, decode_obs_delta, encode_obs_delta, normalize
from dfd.protocol.policy import MAX_OBS_DIM, MAX_PARAMS, Policy, PolicySpec, actions, forward
from dfd.protocol.records import (
    MAX_BATCH_BYTES,
    MAX_BATCH_RECORDS,
    MAX_RECORD_BYTES,
    Result,
    decode_result,
    decode_results,
    encode_result,
    encode_results,
    signed_seed,
    split_seed,
)
from dfd.protocol.runconfig import RunConfig, decode_run_config, encode_run_config

__all__ = [
    "DEFAULT_TABLE_SEED",
    "DEFAULT_TABLE_SIZE",
    "DISCOVER_CONFIG",
    "MAX_BATCH_BYTES",
    "MAX_BATCH_RECORDS",
    "MAX_OBS_DIM",
    "MAX_PARAMS",
    "MAX_RECORD_BYTES",
    "MAX_THETA_BYTES",
    "Keys",
    "NoiseTable",
    "Policy",
    "PolicySpec",
    "ProtocolError",
    "Result",
    "RunConfig",
    "RunningStat",
    "ThetaMessage",
    "actions",
    "decode_obs_delta",
    "decode_result",
    "decode_results",
    "decode_run_config",
    "decode_theta",
    "encode_obs_delta",
    "encode_result",
    "encode_results",
    "encode_run_config",
    "encode_theta",
    "forward",
    "normalize",
    "parse_results_key",
    "run_id_of_key",
    "signed_seed",
    "split_seed",
]
