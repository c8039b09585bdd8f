"""Exception types shown to users as clean one-line errors by the CLI (no bare traceback)."""


class DrnwmError(Exception):
    """Base class: a problem with the user's input, config or environment, explained in words."""


class DataError(DrnwmError):
    """A dataset, trajectory, frame, pose file or index file is missing, corrupt or unusable."""


class UnsafePickleError(DataError):
    """A pickle tried to reference a global that the restricted unpickler does not allow."""


class ConfigError(DrnwmError):
    """A config value is missing, of the wrong type or out of range."""


class ConfigFieldError(ConfigError):
    """A bad value of one field of a config object: "<owner>.<field> <detail>". A caller that holds
    that object under another key re-labels it (`relabeled("masks")` -> "masks.<field> <detail>")
    instead of repeating the check."""

    def __init__(self, owner: str, field: str, detail: str):
        self.owner, self.field, self.detail = owner, field, detail
        super().__init__(f"{owner}.{field} {detail}")

    def relabeled(self, owner: str) -> "ConfigFieldError":
        return ConfigFieldError(owner, self.field, self.detail)


class CheckpointError(DrnwmError):
    """A checkpoint is missing, unreadable, or does not match the model (keys or shapes)."""


class MissingWeightsError(DrnwmError):
    """Pretrained weights (SD-VAE, LoFTR, LPIPS backbone, DreamSim, DUSt3R, NWM...) were not found
    at the local path given; the message says what is missing and how to provide it."""


class TrainingError(DrnwmError):
    """Training cannot go on: a non-finite loss, gradient norm or weight (the message names the step
    and the batch's trajectories). No checkpoint with non-finite weights is ever written."""


class OutputError(DrnwmError, OSError):
    """An output file or folder cannot be written (read-only folder, disk full, a file in the way)."""
