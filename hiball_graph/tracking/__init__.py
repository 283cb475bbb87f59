"""Online tracking (docs/system.md: tracking): SCAAT (``scaat``, the thesis's baseline, §2.4) and the fixed-lag
iSAM2 factor-graph tracker (``isam2``, the product), fed one ``common.Sighting`` at a time.

Modules: ``common`` (Sighting, PoseEstimate, LedMap), ``initialization`` (burst
resection), ``selection`` (SCAAT's view / least-recently-used LED choice), ``runner`` (timing
loop), ``evaluate`` (errors vs truth, latency statistics; reports only), ``pipeline``
(tracker by name, run summary).
"""
