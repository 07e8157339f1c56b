//! Forward pass of the 3-layer network of eq. 1.
//!
//! Sigmoid hidden layer, linear output, with the input and output scaling
//! the model carries (see [`vtp_proto::Network`]). The trainer's BPM uses
//! [`sigmoid`] and the same layout, so what was trained is what runs.

use vtp_proto::Network;

/// The logistic function, the hidden activation of BPM.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Why a network cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MlpError {
    #[error("network arrays disagree with its {inputs}-{hidden}-{outputs} shape: {what}")]
    Shape {
        inputs: usize,
        hidden: usize,
        outputs: usize,
        what: &'static str,
    },
}

/// A network ready to run.
#[derive(Clone, Debug)]
pub struct Mlp {
    network: Network,
}

impl Mlp {
    /// Checks the network's arrays against its shape.
    pub fn new(network: &Network) -> Result<Mlp, MlpError> {
        let (inputs, hidden, outputs) = (
            network.inputs as usize,
            network.hidden as usize,
            network.outputs as usize,
        );
        let shape_error = |what| MlpError::Shape {
            inputs,
            hidden,
            outputs,
            what,
        };
        let checks = [
            (
                network.hidden_weights.len() == hidden * inputs,
                "hidden weights",
            ),
            (network.hidden_bias.len() == hidden, "hidden bias"),
            (
                network.output_weights.len() == outputs * hidden,
                "output weights",
            ),
            (network.output_bias.len() == outputs, "output bias"),
            (network.input_mean.len() == inputs, "input mean"),
            (network.input_scale.len() == inputs, "input scale"),
            (network.output_mean.len() == outputs, "output mean"),
            (network.output_scale.len() == outputs, "output scale"),
        ];
        for (ok, what) in checks {
            if !ok {
                return Err(shape_error(what));
            }
        }
        Ok(Mlp {
            network: network.clone(),
        })
    }

    /// Input width.
    pub fn inputs(&self) -> usize {
        self.network.inputs as usize
    }

    /// Output width.
    pub fn outputs(&self) -> usize {
        self.network.outputs as usize
    }

    /// `output = f(input)`, in the caller's units. Allocation-free.
    pub fn forward(&self, input: &[f32], output: &mut [f32]) {
        let net = &self.network;
        let inputs = net.inputs as usize;
        assert_eq!(input.len(), inputs, "network input width");
        assert_eq!(output.len(), net.outputs as usize, "network output width");
        output.copy_from_slice(&net.output_bias);
        for (unit, weights) in net.hidden_weights.chunks_exact(inputs).enumerate() {
            let mut activation = net.hidden_bias[unit];
            for i in 0..inputs {
                activation += weights[i] * (input[i] - net.input_mean[i]) * net.input_scale[i];
            }
            let hidden = sigmoid(activation);
            let hidden_count = net.hidden as usize;
            for (o, out) in output.iter_mut().enumerate() {
                *out += net.output_weights[o * hidden_count + unit] * hidden;
            }
        }
        for (o, out) in output.iter_mut().enumerate() {
            *out = *out * net.output_scale[o] + net.output_mean[o];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2-2-1-shaped network (outputs = 1) with hand-computed output.
    fn small() -> Network {
        Network {
            inputs: 2,
            hidden: 2,
            outputs: 1,
            hidden_weights: vec![1.0, 0.0, 0.0, -1.0],
            hidden_bias: vec![0.0, 0.5],
            output_weights: vec![2.0, -2.0],
            output_bias: vec![0.25],
            input_mean: vec![1.0, 0.0],
            input_scale: vec![0.5, 1.0],
            output_mean: vec![10.0],
            output_scale: vec![3.0],
        }
    }

    #[test]
    fn forward_matches_hand_computation() {
        let mlp = Mlp::new(&small()).unwrap();
        let mut out = [0.0];
        mlp.forward(&[3.0, 0.5], &mut out);
        // x' = [(3-1)*0.5, 0.5] = [1, 0.5]; h = [s(1), s(0.5 - 0.5)] = [s(1), 0.5]
        let h0 = 1.0 / (1.0 + (-1.0f32).exp());
        let y = 2.0 * h0 - 2.0 * 0.5 + 0.25;
        assert!((out[0] - (y * 3.0 + 10.0)).abs() < 1e-6);
    }

    #[test]
    fn sigmoid_is_stable_at_extremes() {
        assert_eq!(sigmoid(0.0), 0.5);
        assert_eq!(sigmoid(-1000.0), 0.0);
        assert_eq!(sigmoid(1000.0), 1.0);
    }

    #[test]
    fn shape_errors_name_the_array() {
        let mut net = small();
        net.output_bias.push(0.0);
        let error = Mlp::new(&net).unwrap_err();
        assert!(error.to_string().contains("output bias"), "{error}");
    }
}
