"""One module per CLI command; each takes the composed config and the run folder."""


def load_triton_first() -> None:
    """Import triton before MuJoCo renders: triton (torch's compiler, loaded by lightning/timm/torchvision) and
    Mesa's software GL (MuJoCo on a CPU machine) each bring their own LLVM, and importing triton later segfaults."""
    try:
        import triton  # noqa: F401
    except ImportError:
        pass
