"""roadtwin: roadheader pose monitoring from UWB TDOA, PLC fusion, time series and a live twin."""

__version__ = "0.1.0"
