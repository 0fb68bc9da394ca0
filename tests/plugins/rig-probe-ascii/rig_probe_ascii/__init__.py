"""The ASCII-9 probe for rig: its line protocol (``protocol``), the station's driver
(``driver``), its simulator (``sim``) and the plugin object rig finds by entry point
(``plugin``)."""

__version__ = "0.1.0"
