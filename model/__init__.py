"""PAC-Net and its trainer (see the issue tracker); meets the rest of the project only through dataset files."""
