"""Emulated V2X links in user space: profiles, the link model, relays, logs and pcap.

``load_profile`` reads a YAML profile, ``Link`` decides fates and egress times,
``LinkRelay`` runs UDP and TCP relays through a link on a precise reactor.
"""

from testbed.net.link import FATE_NAMES, Fate, Link
from testbed.net.profile import LinkProfile, list_profiles, load_profile, parse_profile
from testbed.net.runtime import LinkRelay

__all__ = ["Fate", "FATE_NAMES", "Link", "LinkProfile", "LinkRelay", "list_profiles", "load_profile", "parse_profile"]
