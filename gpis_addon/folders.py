"""Output folders made and tested for writing before long work starts.

The command line and the Blender operators check a folder before a render or
a study, so that no work is done for outputs that cannot be written, and
remove what they created when the work fails.
"""

import os
import tempfile


class FolderError(ValueError):
    """A folder that cannot hold the outputs (the message names it)."""


def _missing_folders(folder):
    """The folders of ``folder``'s path that do not exist yet, innermost first;
    ``FolderError`` when a file stands where one of them would."""
    missing = []
    parent = folder
    while not os.path.isdir(parent):
        if os.path.exists(parent):
            raise FolderError(f"'{parent}' is not a folder")
        missing.append(parent)
        parent = os.path.dirname(parent)
    return missing


def require_no_file_in_the_way(folder):
    """``folder`` exists or could be made: no file stands where one of its folders would."""
    _missing_folders(folder)


def prepare_folder(folder):
    """Create ``folder`` (with its missing parents) and write and delete a temporary
    file in it.

    Returns the folders created, outermost first (``remove_created`` removes
    them again if the work then fails); nothing is left behind on error.
    """
    missing = _missing_folders(folder)
    created = tuple(reversed(missing))
    try:
        os.makedirs(folder, exist_ok=True)
        handle, probe = tempfile.mkstemp(prefix=".gpis-write-test-", dir=folder)
        os.close(handle)
        os.remove(probe)
    except OSError as exc:
        remove_created(created)
        raise FolderError(f"cannot write into '{folder}' ({exc.strerror or exc})") from None
    return created


def remove_created(folders):
    """Remove the folders ``prepare_folder`` created, innermost first, if still empty."""
    for folder in reversed(folders):
        try:
            os.rmdir(folder)
        except OSError:
            return
