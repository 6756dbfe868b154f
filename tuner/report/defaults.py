"""Named defaults of the report: figure sizes and the PDF's page, each with its reason."""

__all__ = ["FIG_WIDTH_IN", "FIG_DPI", "STEP_ROW_IN", "THRUST_ROW_IN", "BODE_HEIGHT_IN",
           "TITLE_ROOM_IN", "BODE_MAG_DB", "BODE_MIN_MAG", "PDF_PAGE_IN",
           "PDF_LINES_PER_PAGE", "PDF_CHARS_PER_LINE", "FAILURE_FIG_DPI"]

FIG_WIDTH_IN = 11.0
"""Width of every figure [in]: three axes side by side stay readable at 100 dpi in a
1150 px wide page."""
FIG_DPI = 100
"""PNG resolution [dpi]: 1100 px wide, sharp on screen, small enough to embed as a data URI."""
STEP_ROW_IN = 2.4
"""Height of one scenario's row of step responses [in]."""
THRUST_ROW_IN = 2.2
"""Height of one row (one scenario, before or after) of motor thrusts [in]: four motors and
their limit lines need a little less than an angle trace."""
BODE_HEIGHT_IN = 5.6
"""Height of a Bode figure (magnitude and phase rows) [in]."""
TITLE_ROOM_IN = 0.6
"""Extra height for a figure's title [in]."""
BODE_MAG_DB = 60.0
"""Magnitude axis of the Bode plots: +-60 dB shows the crossover and the gain margin of a rate
loop without the integrator's low-frequency rise squeezing them."""
BODE_MIN_MAG = 1e-300
"""|L| floor before the logarithm (a zero of the response would be -inf dB)."""
PDF_PAGE_IN = (8.27, 11.69)
"""A4 portrait [in]."""
PDF_LINES_PER_PAGE = 84
"""Text lines per PDF page at the tables' 6.6 pt monospace font."""
PDF_CHARS_PER_LINE = 104
"""Characters per PDF text line at that font within the page margins."""
FAILURE_FIG_DPI = 90
"""Resolution of the failure report's overview plot [dpi]: a glance, not a measurement."""
