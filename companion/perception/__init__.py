"""Depth model runners, scale fit / filter / checks, edge mask: relative depth in, metric DepthMap out."""
