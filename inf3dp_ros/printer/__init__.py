"""The printer layer below every stage: the printer profile (:mod:`.profile`) and the arm and extruder
descriptions (:mod:`.arm`). It imports no stage; every stage takes its printer settings from here."""

from .profile import DEFAULT_PROFILE, EXTRUDERS, PROFILES, PrinterProfile, get_profile, load_profile, resolve_profile

__all__ = ["DEFAULT_PROFILE", "EXTRUDERS", "PROFILES", "PrinterProfile", "get_profile", "load_profile",
           "resolve_profile"]
