"""One mission: its phases, policy, facts, the fold over them, and the runner that drives it.

``events`` (what is journaled) -> ``fold`` (the pure state machine, over ``state``) ->
``commands`` (what the fold asks robots to do) -> ``runner`` (the asyncio shell that journals,
folds and carries out); ``monitor`` turns the policy into facts, ``planning`` turns the state
into plan requests and plans into facts, ``survey`` and ``world`` make the map.
"""

from .fold import apply as apply
from .fold import replay as replay
from .phases import TRANSITIONS as TRANSITIONS
from .phases import MissionPhase as MissionPhase
from .phases import TransitionError as TransitionError
from .phases import check_transition as check_transition
from .policy import ReplanPolicy as ReplanPolicy
from .runner import CommandError as CommandError
from .runner import MissionRunner as MissionRunner
from .runner import Outcome as Outcome
from .spec import MissionSpec as MissionSpec
from .state import MissionState as MissionState
