"""Objaverse-XL fetching for the `fetch` stage (anymate_data/stages/fetch.py).

options.py     the `[fetch]` options
candidates.py  annotation files, id lists, the candidates file
selection.py   annotation rows -> candidates, column-wise and streamed: the rules (type filter, id list, order, limit)
download.py    which candidates to download, and the calls into the package's downloaders
github.py      GitHubDownloader subclass: timeouts, no prompts, non-fatal LFS, safe hashing, per-repo outcomes
web.py         Sketchfab / Smithsonian downloader subclasses: streamed, timed, size-capped downloads
outcomes.py    the package's callbacks: verified files into RUN/sources, one outcome per candidate
limits.py      bounded commands and HTTP downloads; what a repository's files may be
settings.py    how settings reach the package's pool processes; git's environment
"""
