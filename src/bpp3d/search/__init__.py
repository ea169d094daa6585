"""BPP-k lookahead search (section 3.4)."""

from bpp3d.search.lookahead import SAMPLINGS, LookaheadPolicy, Planner, SearchConfig, search

__all__ = ["SAMPLINGS", "LookaheadPolicy", "Planner", "SearchConfig", "search"]
