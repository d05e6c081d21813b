"""A Foxglove layout for ivm's channels (``deploy/foxglove/``; ``ivm foxglove --layout FILE`` for a robot's cameras).

One row per camera: the frame with its novelty map over it (an image overlay at 45 %), and the map
alone; below, one plot of every camera's score and online decision, and the last events.
Written with foxglove-sdk's layout model (``foxglove.layouts``).
"""

from __future__ import annotations

import foxglove.layouts as fl

from .channels import PREFIX


def layout(cameras: list[str]) -> fl.Layout:
    """The layout of ``cameras`` (at least one)."""
    if not cameras:
        raise ValueError("a Foxglove layout needs at least one camera")
    rows = []
    for cam in cameras:
        image, novelty = f"{PREFIX}/{cam}/image", f"{PREFIX}/{cam}/novelty"
        over = fl.ImagePanel(title=f"{cam}: frame and novelty", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
            image_topic=image, overlay_topics=[fl.ImageOverlayTopicConfig(id=f"{cam}-novelty", topic=novelty,
                                                                           opacity=0.45, visible=True)])))
        alone = fl.ImagePanel(title=f"{cam}: novelty map", config=fl.ImageConfig(
            image_mode=fl.ImageModeConfig(image_topic=novelty)))
        rows.append(fl.SplitItem(content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=over), fl.SplitItem(content=alone)])))
    series = []
    for cam in cameras:
        series += [fl.PlotSeries(value=f"{PREFIX}/{cam}/score.score", label=f"{cam} score",
                                 timestamp_method="receiveTime"),
                   fl.PlotSeries(value=f"{PREFIX}/{cam}/score.decision", label=f"{cam} interesting",
                                 timestamp_method="receiveTime", line_interpolation="step")]
    bottom = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=fl.PlotPanel(title="interestingness",
                                                        config=fl.PlotConfig(paths=series, show_legend=True))),
        fl.SplitItem(content=fl.RawMessagesPanel(title="events", config=fl.RawMessagesConfig(
            topic_path=f"{PREFIX}/{cameras[0]}/event")))])
    return fl.Layout(content=fl.SplitContainer(direction="column", items=[*rows, fl.SplitItem(content=bottom)]))
