"""Offline identification of the cylinder's θ = [b/m, βe/m, βe·Ci/m, βe·kq/m] from logged excitation runs
(ehservo-rt's telemetry CSV): eq. (6) integrated over each period, filtered, decimated and whitened, solved by least
squares with standard errors; the result written as a scenario with its parameter box (docs/identification.md)."""

from ehservo.identification.equations import KnownModel
from ehservo.identification.logs import Log, LogError, Segment, read_log, read_logs
from ehservo.identification.pipeline import Estimate, IdentificationResult, estimate, identify

__all__ = ["Estimate", "IdentificationResult", "KnownModel", "Log", "LogError", "Segment", "estimate", "identify",
           "read_log", "read_logs"]
