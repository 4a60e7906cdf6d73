"""Where the fixture files live: ``tests/fixtures/`` (each with its notice), so a clone alone runs the tests."""

from pathlib import Path

FIXTURES = Path(__file__).resolve().parent / "fixtures"
GCODE = FIXTURES / "gcode"
BENCHY = GCODE / "benchy_prusaslicer.gcode"
ODRIVE_DBC = FIXTURES / "odrive" / "odrive-cansimple.dbc"
DEVICES_MD = FIXTURES / "reference" / "devices.md"
