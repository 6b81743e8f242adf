"""`vidar serve`: a policy behind openpi's websocket + msgpack protocol, for robots on another machine.

`messages` (requests in openpi's ALOHA convention -> vidar observations), `server` (the websocket server: API key, one episode stream per connection, a
fair queue, batching of concurrent requests; `BackgroundServer` runs one on a thread for tests and
benchmarks). The wire format both sides share (msgpack with numpy arrays, no pickle) is `vidar.wire`,
below this package; the client side is the policy `remote` (vidar.policies.remote).
"""
