"""The adapter layer's error hierarchy."""

from __future__ import annotations


class AdapterError(Exception):
    """Base class of every error a robot adapter raises on purpose."""

    def __init__(self, robot: str, message: str) -> None:
        super().__init__(f"{robot}: {message}")
        self.robot = robot


class NotConnectedError(AdapterError):
    """The robot was used before ``await connect()`` or after ``close()``."""


class CommandRejectedError(AdapterError):
    """The robot refused a command; ``code`` carries the protocol's result code."""

    def __init__(self, robot: str, command: str, code: str, message: str = "") -> None:
        super().__init__(robot, f"{command} rejected ({code}){': ' + message if message else ''}")
        self.command = command
        self.code = code


class AdapterConfigError(ValueError):
    """An adapter's configuration is wrong: ``where.field`` names the value, ``expected`` what it must be."""

    def __init__(self, where: str, field: str, expected: str) -> None:
        super().__init__(f"{where}.{field}: expected {expected}")
        self.where = where
        self.field = field
        self.expected = expected
