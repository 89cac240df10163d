"""The flowdance client SDK: HTTP clients of the reward and flow services, their WebSocket
endpoints (`RewardSocket` for POST /reward, `FrameStreams` for frame streams), the wire codec and
the generated protobuf messages. Needs only httpx, websockets, numpy and protobuf
(``pip install 'flowdance[client]'``).

    from flowdance_client import RewardClient, RewardSocket
"""

from flowdance_client.api import RewardModelInfo, RewardResult, RewardScorer, ServiceError, ServiceUnavailable, TrackInfo
from flowdance_client.clients import FlowClient, RewardClient
from flowdance_client.sockets import RewardSocket
from flowdance_client.streams import FrameStreams

__all__ = ["FlowClient", "FrameStreams", "RewardClient", "RewardModelInfo", "RewardResult", "RewardScorer", "RewardSocket", "ServiceError", "ServiceUnavailable", "TrackInfo"]
