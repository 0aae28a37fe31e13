"""A third-party controller on the ncs wire contract (docs/wire-contract.md): plain zenoh and numpy.

A periodic saturated LQR on the chapter-2 system: u = sat(K x), K = [-0.4991, -0.9546],
|u| <= 5, answered with a 3-step scheduled plan (the next measurement is due 3 steps later).

    python docs/examples/lqr_controller.py --run-id ch2-event --listen tcp/127.0.0.1:7450
    ncs play REC.mcap --test-controller --connect tcp/127.0.0.1:7450
"""

import argparse
import json

import numpy as np
import zenoh

A = np.array([[1.1, 1.0], [0.0, 1.3]])
B = np.array([[1.0], [1.0]])
K = np.array([[-0.4991, -0.9546]])
H = 3


def plan(t, x):
    xs, us = [np.asarray(x, float)], []
    for _ in range(H):
        u = np.clip(K @ xs[-1], -5.0, 5.0)
        us.append(u)
        xs.append(A @ xs[-1] + B @ u)
    return {"t": t, "inputs": np.array(us).tolist(), "nominal": np.array(xs).tolist(), "sample_after": H,
            "kind": "scheduled", "lam": [], "cost": 0.0, "status": "optimal", "iterations": 0, "note": ""}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--run-id", required=True)
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    a = p.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", json.dumps(a.listen))
    conf.insert_json5("connect/endpoints", json.dumps(a.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    root = f"ncs/{a.run_id}"
    with zenoh.open(conf) as session:
        inbox = session.declare_subscriber(f"{root}/**")  # a FIFO: measurements and control/stop
        session.put(f"{root}/control/ready", json.dumps({"type": "control", "node": "controller",
                                                         "data": {"verb": "ready"}}))
        seq = 0
        while True:
            sample = inbox.recv()
            key = str(sample.key_expr)
            if key.endswith("/control/stop"):
                break
            if not key.endswith("/rx/uplink/measurement"):
                continue  # our own puts, and whatever else is under the run
            m = json.loads(sample.payload.to_bytes())
            vt = float(m["hop"]["vt_delivered"])
            if seq == 0:  # no trigger tables: a periodic controller
                session.put(f"{root}/controller/design",
                            json.dumps({"type": "design", "node": "controller", "vt": vt, "tables": None}))
            session.put(f"{root}/tx/downlink/plan", json.dumps(
                {"type": "plan", "seq": seq, "answers": m["seq"], "vt": vt, "plan": plan(m["t"], m["x"])}))
            seq += 1


if __name__ == "__main__":
    main()
