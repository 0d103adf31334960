"""Vehicle presets built from opendbc's DBCs and CarSpecs (``--vehicle PLATFORM``)."""
