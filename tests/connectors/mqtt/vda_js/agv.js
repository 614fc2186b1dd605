// vda-5050-lib's AGV controller with its virtual AGV adapter, for fleetmesh's VDA 5050 profile to drive.
// Prints {"ready": true} once connected and {"dropped": [...]} (inbound messages it refused) on SIGTERM.
"use strict";
const { AgvController, VirtualAgvAdapter } = require("vda-5050-lib");
const { args, dropped, say } = require("./common");

async function main() {
    const { agvId, clientOptions } = args();
    const controller = new AgvController(agvId, clientOptions,
        { agvAdapterType: VirtualAgvAdapter, publishVisualizationInterval: 200 },
        { initialPosition: { mapId: "hall", x: 0, y: 0, theta: 0, lastNodeId: "home" }, vehicleSpeed: 4, tickRate: 20 });
    await controller.start();
    // The virtual adapter publishes an empty factsheet; give it one that lists the actions it defines.
    const adapter = controller._agvAdapter;
    const agvActions = adapter.actionDefinitions.map(d => ({
        actionType: d.actionType,
        actionScopes: [].concat(d.actionScopes).map(s => s.toUpperCase()),
    })).concat(["cancelOrder", "stateRequest", "factsheetRequest"].map(t => ({ actionType: t, actionScopes: ["INSTANT"] })));
    controller.updateFactsheet({
        typeSpecification: { seriesName: "VirtualAgvAdapter", agvKinematic: "OMNI", agvClass: "CARRIER", maxLoadMass: 0,
                             localizationTypes: ["NATURAL"], navigationTypes: ["AUTONOMOUS"] },
        physicalParameters: { speedMin: 0, speedMax: 4, accelerationMax: 1, decelerationMax: 1, heightMin: 0.2,
                              heightMax: 0.5, width: 0.6, length: 0.9 },
        protocolLimits: { maxStringLens: {}, maxArrayLens: {}, timing: { minOrderInterval: 0, minStateInterval: 0 } },
        protocolFeatures: { optionalParameters: [], agvActions },
        agvGeometry: {},
        loadSpecification: {},
    });
    say({ ready: true });
    process.on("SIGTERM", async () => {
        await controller.stop();
        say({ dropped });
        process.exit(0);
    });
}

main().catch(err => {
    say({ fatal: String(err && err.stack || err) });
    process.exit(1);
});
