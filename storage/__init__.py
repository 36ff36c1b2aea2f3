"""Where bytes live and how they are written and named: the I/O layer under every other package.

- :mod:`.store`: a build's or a source's root, a local path or an fsspec URL, with operations whose
  semantics hold on object stores (atomic writes, signatures, exclusive creation);
- :mod:`.atomic`: local writes that are never visible half-written (temporary name, then rename);
- :mod:`.digest`: sha256 content hashes of files and folders, local or remote.

It imports no other fleetdata package.
"""
