"""Matchers: the streaming interface, the registry, and the built-in matchers."""

from gravnav.matchers.base import Fix, Matcher, MatcherConfig
from gravnav.matchers.registry import available, make_config, make_matcher, matcher_class, register

__all__ = ["Fix", "Matcher", "MatcherConfig", "available", "make_config", "make_matcher", "matcher_class", "register"]
