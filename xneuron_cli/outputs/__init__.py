"""What a run is shown as: figures (``plots``), one self-contained HTML report (``report``) and mp4 videos of
recorded episodes, edits and plays (``video``)."""
