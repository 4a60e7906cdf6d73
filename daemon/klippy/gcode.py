"""The console's G-code, parsed as Klipper reads it: a script is lines; a line is one command.

Two forms: traditional commands (a letter and a number, then letter-value words: ``G1 X10 Y-2.5 F3000``, also
written packed, ``G1X10``) and extended ones (``SDCARD_PRINT_FILE FILENAME="my part.gcode"``: a name, then
``KEY=VALUE`` words, a value in double quotes may hold spaces). Names and keys are case-insensitive.
``;`` starts a comment, except inside a quoted value; a leading line number (``N12``) and a trailing checksum
(``*71``) are dropped. ``M117``/``M118`` take the rest of the line as their message.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

_TRADITIONAL = re.compile(r"([A-Za-z])\s*([-+]?[0-9]*\.?[0-9]*)")
_TRADITIONAL_NAME = re.compile(r"[A-Za-z][0-9]+(\.[0-9]+)?")
_LINE_NUMBER = re.compile(r"^[Nn][0-9]+\s*")
_CHECKSUM = re.compile(r"\*[0-9]+\s*$")
_EXTENDED_WORD = re.compile(r'\s*([A-Za-z0-9_]+)=("(?:[^"]*)"|[^\s"]*)')
#: Commands whose argument is the raw rest of the line.
MESSAGE_COMMANDS = frozenset({"M117", "M118"})


class GcodeSyntaxError(ValueError):
    """A console line that cannot be read; the message names the line and what is wrong."""


@dataclass(frozen=True)
class Command:
    name: str  # upper case: "G1", "SDCARD_PRINT_FILE"
    params: dict[str, str] = field(default_factory=dict)  # keys upper case, values as written
    message: str = ""  # M117/M118: the rest of the line
    line: str = ""  # the line as written, for error messages

    def number(self, key: str, default: float | None = None) -> float | None:
        """A parameter as a number; GcodeSyntaxError names the parameter when it is not one."""
        raw = self.params.get(key)
        if raw is None or raw == "":
            return default
        try:
            value = float(raw)
        except ValueError:
            raise GcodeSyntaxError(f"Unable to parse '{raw}' as a number for {key} in '{self.line}'") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise GcodeSyntaxError(f"{key}={raw} is not a finite number in '{self.line}'")
        return value


def _strip_comment(line: str) -> str:
    quoted = False
    for i, char in enumerate(line):
        if char == '"':
            quoted = not quoted
        elif char == ";" and not quoted:
            return line[:i]
    return line


def parse_line(line: str) -> Command | None:
    """One line as a Command, or None when it holds nothing (blank, only a comment)."""
    text = _CHECKSUM.sub("", _LINE_NUMBER.sub("", _strip_comment(line).strip())).strip()
    if not text:
        return None
    head, _, rest = text.partition(" ")
    name_match = _TRADITIONAL_NAME.match(text)
    after = text[name_match.end():name_match.end() + 1] if name_match is not None else ""
    # Traditional when the name is followed by nothing, a space or a packed word (G1X10); A1_MACRO is extended.
    if name_match is not None and (after == "" or after.isspace() or after.isalpha()):
        name = name_match.group(0).upper()
        tail = text[name_match.end():]
        if name in MESSAGE_COMMANDS:
            return Command(name, {}, tail.strip(), line.strip())
        return Command(name, _traditional_params(tail, line), "", line.strip())
    if "=" in head:
        raise GcodeSyntaxError(f"Malformed command '{line.strip()}'")
    return Command(head.upper(), _extended_params(rest, line), "", line.strip())


def _traditional_params(tail: str, line: str) -> dict[str, str]:
    params: dict[str, str] = {}
    pos = 0
    compact = tail.strip()
    while pos < len(compact):
        if compact[pos].isspace():
            pos += 1
            continue
        match = _TRADITIONAL.match(compact, pos)
        if match is None or match.end() == pos:
            raise GcodeSyntaxError(f"Malformed command '{line.strip()}'")
        params[match.group(1).upper()] = match.group(2)
        pos = match.end()
    return params


def _extended_params(rest: str, line: str) -> dict[str, str]:
    params: dict[str, str] = {}
    pos = 0
    while pos < len(rest):
        if rest[pos].isspace():
            pos += 1
            continue
        match = _EXTENDED_WORD.match(rest, pos)
        if match is None:
            raise GcodeSyntaxError(f"Malformed command '{line.strip()}': expected KEY=VALUE at '{rest[pos:]}'")
        value = match.group(2)
        params[match.group(1).upper()] = value[1:-1] if value.startswith('"') else value
        pos = match.end()
    return params


def parse_script(script: str) -> list[Command]:
    """Every command of a script, in order; the first bad line raises GcodeSyntaxError."""
    commands = []
    for line in script.splitlines():
        command = parse_line(line)
        if command is not None:
            commands.append(command)
    return commands
