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
    const processed = new Promise((resolve, reject) => {
        master.assignOrder(agvId, { orderId: "interop-1", orderUpdateId: 0, nodes, edges }, {
            onOrderProcessed: (withError, byCancelation, active, ctx) => {
                if (withError) reject(new Error(`order failed: ${JSON.stringify(withError)}`));
                else resolve({ byCancelation, active, lastNodeId: ctx.state.lastNodeId,
                               position: ctx.state.agvPosition });
            },
            onNodeTraversed: (node) => seen.traversed.push(node.nodeId),
            onEdgeTraversed: (edge) => seen.edges.push(edge.edgeId),
        }).catch(reject);
    });
    const result = await withTimeout(processed, 60000, "order processed");
    say({ done: { ...result, ...seen, dropped } });
    await master.stop();
    process.exit(0);
}

main().catch(err => {
    say({ fatal: String(err && err.stack || err), dropped });
    process.exit(1);
});
