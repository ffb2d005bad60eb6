"""Exception hierarchy of the MRC engine.

Every error a user can cause (a bad file, a bad parameter, a sequence the method cannot
handle) is an :class:`MRCError`; the command-line tools turn it into a one-line message and
a non-zero exit code. Anything else is a bug. A live frame that tracking cannot follow is
not an error: it comes back as a :class:`~mrc.engine.compensator.Prediction` with
``lost=True`` and the reason.
"""

from __future__ import annotations

__all__ = [
    "InputError",
    "MRCError",
    "ModelError",
    "NotEnoughCornersError",
    "OutputError",
    "PacsError",
    "SequenceError",
    "UnsupportedMethodError",
]


class MRCError(Exception):
    """Base class of every error the MRC package raises on purpose."""


class InputError(MRCError, ValueError):
    """An argument (array, parameter, mask) is not what the function expects.

    Parameters
    ----------
    *args
        The message (one line, starting with the parameter: ``"jobs: expected ..."``).
    param : str, optional
        The parameter the error is about (``"jobs"``), for callers that name it in their own
        terms: the command line turns it into its flag (``--jobs``) without reading the
        message. None when the error is not about one parameter.

    Examples
    --------
    >>> exc = InputError("jobs: expected a positive int, got 0", param="jobs")
    >>> exc.param, str(exc)
    ('jobs', 'jobs: expected a positive int, got 0')
    """

    def __init__(self, *args: object, param: str | None = None) -> None:
        super().__init__(*args)
        self.param = param


class SequenceError(InputError):
    """A sequence (file, folder, array) cannot be read or is not a 2D grey-level cine."""


class NotEnoughCornersError(MRCError, ValueError):
    """Shi-Tomasi found too few corners in a region to build the model."""


class ModelError(MRCError, ValueError):
    """The motion-related model cannot be learnt from the contrasted frames."""


class UnsupportedMethodError(MRCError, ValueError):
    """A method cannot run on this sequence (e.g. CRD without a visible diaphragm)."""


class OutputError(MRCError, OSError):
    """An output path cannot be written (checked up front, or failed during the write).

    Also an :class:`OSError`, so code that caught the write's own error keeps working.
    """


class PacsError(MRCError):
    """The DICOMweb server cannot be reached, refuses us, or answers something unusable."""
