"""Tools that work from a bag, with no running stack: analysis, plots, report, refilter."""
