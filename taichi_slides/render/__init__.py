"""Pictures of run files and of avalanches found on the fly: `python -m taichi_slides.render`.

    maps     brick geometry, Fig. 1 toppling maps, the exact 16-bit PNG and its read-back
    movies   avalanche movies step by step and pile movies (GIF, a fixed palette)
    jobs     what each form of the command does: stored frames or maps, a searched avalanche, the pile
    cli      the command's forms and flags, checked before any work (docs/cli-render.md)

Nothing here imports Taichi until a search or a pile movie starts an engine.
"""
