"""Run files: the claim on an output name, the one writer, the one reader, and the layout.

    layout   the file's names, format version, chunking and the state's SHA-256
    errors   RunFileError (a file refused), RunWriteError (a write failed), reason
    claim    check_output, OutputClaim (NAME.lock), claimed_by, new_temp (NAME.partial-PID)
    reader   read_run -> RunData
    writer   RunWriter
    failures a failed write as one RunWriteError; unclosed_files (a program must os._exit then)

The package itself re-exports the names other modules use, so that
`from taichi_slides.recorder import read_run` keeps working for scripts; the
package's own modules import from the module that defines a name.
"""
from .claim import CLAIM_SUFFIX, OutputClaim, check_output, claimed_by, new_temp
from .errors import RunFileError, RunWriteError, reason
from .failures import unclosed_files
from .layout import FORMAT, MODEL_NAME, MODEL_NAMES, library_versions, record_chunk, state_digest
from .reader import RunData, read_run
from .writer import RunWriter

__all__ = ["CLAIM_SUFFIX", "FORMAT", "MODEL_NAME", "MODEL_NAMES", "OutputClaim", "RunData", "RunFileError", "RunWriteError",
           "RunWriter", "check_output", "claimed_by", "library_versions", "new_temp", "read_run", "reason",
           "record_chunk", "state_digest", "unclosed_files"]
