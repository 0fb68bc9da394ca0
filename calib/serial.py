"""The probe's serial number as printed on its housing (no numpy: the command line and the
records check serials without loading the mathematics)."""

import re

SERIAL_PATTERN = re.compile(r"PR-[0-9]{6}")  # ASCII digits only
