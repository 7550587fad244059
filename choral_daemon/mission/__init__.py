"""One mission: its phases, policy, events, the fold over them, and the runner that drives it."""

from .phases import TRANSITIONS as TRANSITIONS
from .phases import MissionPhase as MissionPhase
from .phases import TransitionError as TransitionError
from .phases import check_transition as check_transition
from .policy import ReplanPolicy as ReplanPolicy
from .runner import CommandError as CommandError
from .runner import MissionRunner as MissionRunner
from .spec import MissionSpec as MissionSpec
