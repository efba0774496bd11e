"""Stage `report`: the HTML or Markdown report (figures, metrics, settings)."""
