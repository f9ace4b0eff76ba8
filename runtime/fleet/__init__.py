"""The fleet link: measurements and estimates shared between robots over Zenoh, authenticated.

``codec`` (payload encodings), ``auth`` (HMAC-SHA256 envelopes, replay protection), ``clock``
(apparent clock offsets), ``link`` (Zenoh session), ``hub`` (estimator role), ``node`` (one
member process). See ``docs/fleet.md``.
"""
