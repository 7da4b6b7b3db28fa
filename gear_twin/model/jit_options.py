"""
Compile options shared by the numba kernels (no ROS imports).

FASTMATH: LLVM's fast-math flags without 'nnan'/'ninf', so NaNs and infinities propagate to the
input checks instead of being assumed away.

NoAliasCompiler: numba's default compiler pipeline with ``Flags.noalias`` set, so every pointer
argument of the compiled function (each array argument's data) carries LLVM's ``noalias``
attribute. Without it LLVM cannot tell that the arrays a loop over the modes writes (the modal
state, the outputs) do not overlap the tables it reads, and guards every vectorised loop with
runtime overlap checks, one pair of compares per written-read pair of arrays, on every entry:
~100 instructions before a 20-mode loop of ~25 vector operations (measured). Contract of a
kernel compiled with it: no array written by the kernel shares memory with another array
argument (every caller passes distinct arrays; dynamics.advance and the twin's workspaces
allocate each scratch array on its own). Breaking it is undefined behaviour, not an error.
"""

from numba.core.compiler import Compiler

FASTMATH = {'nsz', 'arcp', 'contract', 'afn', 'reassoc'}


class NoAliasCompiler(Compiler):
    """numba's default pipeline, compiling with array arguments marked noalias."""

    def __init__(self, typingctx, targetctx, library, args, return_type, flags, *rest):
        """Set the compile flags' noalias, then build numba's default pipeline."""
        flags.noalias = True
        super().__init__(typingctx, targetctx, library, args, return_type, flags, *rest)
