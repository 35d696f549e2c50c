"""The tool's own error types. Every failure a user can cause is one of these:
the command prints its message on one line and exits with `exit_code`."""


class SurgeryError(Exception):
    """Bad input or usage: nothing is written, exit code 2.

    The message is one line that names the file, the node or the option at fault; the command
    prints it as `onnx-surgery: error: ...`.

    Examples:
        >>> try:
        ...     onnx_surgery.surgery("models/cartpole_obs2.onnx", "models/cartpole_obs4.onnx", init="copy")
        ... except onnx_surgery.SurgeryError as e:
        ...     print(e.exit_code)
        2
    """

    exit_code = 2


class NotPreservedError(SurgeryError):
    """A surgery expected to preserve the old function did not (exit code 3).

    Raised by `surgery(..., strict=True)`; the command exits 3 and writes nothing unless `--force`.

    Args:
        message (str): the one-line message.
        result (Result | None): the `Result` that failed its verification, for a look at it.

    Examples:
        >>> try:
        ...     res = onnx_surgery.surgery(old, new, strict=True)
        ... except onnx_surgery.NotPreservedError as e:
        ...     print(e.result.verification.max_abs_diff)
    """

    exit_code = 3

    def __init__(self, message, result=None):
        super().__init__(message)
        self.result = result
