// vda-5050-lib's master controller driving one AGV (a fleetmesh robot behind the egress):
// initPosition to (0, 0) on node n0, then a four-node order; prints what it saw as JSON lines and
// {"done": {...}} at the end (exit 0), or {"fatal": ...} (exit 1).
"use strict";
const { MasterController, BlockingType } = require("vda-5050-lib");
const { args, dropped, say } = require("./common");

const STOPS = [["n0", 0, 0], ["n1", 2, 0], ["n2", 2, 2], ["n3", 0, 2]];

function withTimeout(promise, ms, what) {
    return Promise.race([promise, new Promise((_, reject) => setTimeout(() => reject(new Error(`timeout: ${what}`)), ms))]);
}

async function main() {
    const { agvId, clientOptions } = args();
    const master = new MasterController(clientOptions, {});
    await master.start();
    const seen = { traversed: [], edges: [], actions: [] };

    const positioned = new Promise((resolve, reject) => {
        master.initiateInstantActions(agvId, {
            instantActions: [{
                actionId: "init-1", actionType: "initPosition", blockingType: BlockingType.Hard,
                actionParameters: [{ key: "x", value: 0 }, { key: "y", value: 0 }, { key: "theta", value: 0 },
                                   { key: "mapId", value: "hall" }, { key: "lastNodeId", value: "n0" }],
            }],
        }, {
            onActionStateChanged: (state) => {
                seen.actions.push(state.actionStatus);
                if (state.actionStatus === "FINISHED") resolve(state);
                if (state.actionStatus === "FAILED") reject(new Error(`initPosition failed: ${state.resultDescription}`));
            },
            onActionError: (error) => reject(new Error(`initPosition error: ${JSON.stringify(error)}`)),
        }).catch(reject);
    });
    await withTimeout(positioned, 30000, "initPosition");
    say({ positioned: true });

    const nodes = STOPS.map(([nodeId, x, y], i) => ({
        nodeId, sequenceId: 2 * i, released: true, actions: [],
        nodePosition: { x, y, theta: 0, mapId: "hall", allowedDeviationXY: 0.5 },
    }));
    const edges = nodes.slice(1).map((n, i) => ({
        edgeId: `e${i}`, sequenceId: 2 * i + 1, startNodeId: nodes[i].nodeId, endNodeId: n.nodeId, released: true,
        actions: [],
    }));
    const assign = (order) => new Promise((resolve, reject) => {
        master.assignOrder(agvId, order, {
            onOrderProcessed: (withError, byCancelation, active, ctx) => {
                if (withError) reject(new Error(`order failed: ${JSON.stringify(withError)}`));
                else resolve({ byCancelation, active, lastNodeId: ctx.state.lastNodeId,
                               position: ctx.state.agvPosition, newBaseRequest: ctx.state.newBaseRequest });
            },
            onNodeTraversed: (node) => seen.traversed.push(node.nodeId),
            onEdgeTraversed: (edge) => seen.edges.push(edge.edgeId),
        }).catch(reject);
    });
    const result = await withTimeout(assign({ orderId: "interop-1", orderUpdateId: 0, nodes, edges }), 60000,
                                     "order processed");
    say({ done: { ...result, ...seen, dropped } });

    // Base and horizon, then an order update that releases the horizon (stitched at the base end).
    const node = (nodeId, seq, x, y, released) => ({ nodeId, sequenceId: seq, released, actions: [],
        nodePosition: { x, y, theta: 0, mapId: "hall" } });
    const edge = (a, b) => ({ edgeId: `${a.nodeId}-${b.nodeId}`, sequenceId: a.sequenceId + 1, startNodeId: a.nodeId,
        endNodeId: b.nodeId, released: b.released, actions: [] });
    const base = [node("n3", 0, 0, 2, true), node("n4", 2, 0, 0, true), node("n5", 4, 2, 0, false)];
    const first = await withTimeout(assign({ orderId: "interop-2", orderUpdateId: 0, nodes: base,
        edges: [edge(base[0], base[1]), edge(base[1], base[2])] }), 60000, "base processed");
    say({ base: first });
    const update = [node("n4", 2, 0, 0, true), node("n5", 4, 2, 0, true)];
    const second = await withTimeout(assign({ orderId: "interop-2", orderUpdateId: 1, nodes: update,
        edges: [edge(update[0], update[1])] }), 60000, "update processed");
    say({ update: { ...second, traversed: seen.traversed, dropped } });
    await master.stop();
    process.exit(0);
}

main().catch(err => {
    say({ fatal: String(err && err.stack || err), dropped });
    process.exit(1);
});
