"""Imports every built-in matcher module so that their ``@register`` decorators run."""

from gravnav.matchers import ins_only  # noqa: F401
from gravnav.matchers import tercom  # noqa: F401
from gravnav.matchers import iccp  # noqa: F401
from gravnav.matchers import sitan  # noqa: F401
from gravnav.matchers import particle_filter  # noqa: F401
from gravnav.matchers import mpf  # noqa: F401
